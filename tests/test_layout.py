"""The layers hold: the library (its command line included) and the systems import no script of
``experiments/``, the systems import nothing of the library, and no module of ``experiments``,
``mad_gnn`` or ``envs`` is in an import cycle (imports inside functions count: they run too)."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("experiments", "mad_gnn", "envs")


def _module(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: pathlib.Path, modules: set[str]) -> set[str]:
    """The project modules ``path`` imports, anywhere in it."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        out |= {n for n in names if n in modules}
    return out


def _graph() -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    modules = {_module(p) for p in files}
    return {_module(p): _imports(p, modules) - {_module(p)} for p in files}


def test_the_library_and_the_systems_import_no_script():
    graph = _graph()
    bad = {
        m: sorted(d for d in deps if d.startswith("experiments"))
        for m, deps in graph.items()
        if m.startswith(("mad_gnn", "envs"))
    }
    assert not {m: d for m, d in bad.items() if d}, bad
    # envs knows nothing of the library
    assert not {
        m: sorted(d) for m, d in graph.items() if m.startswith("envs") and any(x.startswith("mad_gnn") for x in d)
    }


def test_no_import_cycle():
    graph = _graph()
    done, stack = set(), []

    def visit(m):
        if m in stack:
            raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(m) :] + [m]))
        if m in done:
            return
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            # `import a.b.c` runs a and a.b first; a package's __init__ importing its children is not a cycle
            if not m.startswith(d + "."):
                visit(d)
        stack.pop()
        done.add(m)

    for m in sorted(graph):
        visit(m)
