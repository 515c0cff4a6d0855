"""The XLA settings the commands and the scripts apply (mad_gnn.xla, mad_gnn.cli.prepare), and that importing
``experiments`` applies none, checked in fresh processes: they act before JAX starts."""

import ast
import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

CACHE_VARIABLES = ("MAD_GNN_CACHE", "JAX_COMPILATION_CACHE_DIR", "JAX_ENABLE_COMPILATION_CACHE")
CACHE = "import jax; c = jax.config; print(c.jax_enable_compilation_cache, c.jax_compilation_cache_dir)"


def probe(code: str, **env) -> list[str]:
    """``code``'s stdout, split, in a fresh process without the suite's cache settings (plus ``env``)."""
    base = {k: v for k, v in os.environ.items() if k not in CACHE_VARIABLES}
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env={**base, **env}, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout.split()


# Importing experiments, its benchmarks (the suite collects test_flops in every worker) or any other
# of its modules sets nothing: the environment stays as it was (but for the one flag of importing
# mad_gnn, which `import experiments` alone does not import), and JAX's settings stay its defaults.
IMPORTS = """
import importlib, json, os, pkgutil, sys
env = [dict(os.environ)]
import experiments
env.append(dict(os.environ))
import experiments.benchmarks.flops
env.append(dict(os.environ))
for m in pkgutil.walk_packages(experiments.__path__, "experiments."):
    importlib.import_module(m.name)
env.append(dict(os.environ))
import jax
print(json.dumps({"env": env, "config": {k: repr(v) for k, v in jax.config.values.items()}}))
"""


def test_importing_experiments_or_any_of_its_modules_changes_no_setting_and_writes_nothing_home(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    base = {k: v for k, v in without_the_flag().items() if k not in CACHE_VARIABLES}
    run = lambda code: subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**base, "HOME": str(home)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    res = run(IMPORTS)
    assert res.returncode == 0, res.stderr[-3000:]
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    before, after_package, after_flops, after_all = seen["env"]
    assert after_package == before  # XLA_FLAGS included: `import experiments` imports nothing of mad_gnn

    # what importing JAX alone sets (its own variables, TF_CPP_MIN_LOG_LEVEL ...) and JAX's defaults
    res = run(
        "import json, os; env = dict(os.environ); import jax; "
        "print(json.dumps({'env': [env, dict(os.environ)], 'config': {k: repr(v) for k, v in jax.config.values.items()}}))"  # noqa: E501
    )
    assert res.returncode == 0, res.stderr[-3000:]
    plain = json.loads(res.stdout.strip().splitlines()[-1])
    by_jax = {k: v for k, v in plain["env"][1].items() if plain["env"][0].get(k) != v}
    defaults = plain["config"]

    def but_flags(env):
        return {k: v for k, v in env.items() if k != "XLA_FLAGS"}

    for after in (after_flops, after_all):
        assert but_flags(after) == but_flags(before | by_jax)
        assert after["XLA_FLAGS"].split() == before.get("XLA_FLAGS", "").split() + [f"{FLAG}=false"]
    for name in ("jax_enable_compilation_cache", "jax_compilation_cache_dir"):
        assert seen["config"][name] == defaults[name], name
    changed = {k: (defaults[k], v) for k, v in seen["config"].items() if k in defaults and defaults[k] != v}
    assert not changed, changed
    assert not list(home.rglob("*")), sorted(map(str, home.rglob("*")))


# What a script's main sets (mad_gnn.cli.prepare, as the commands): before or after it imports JAX
PREPARE = {
    "jax first": "import jax; from mad_gnn.cli import prepare; prepare(); " + CACHE,
    "prepare first": "from mad_gnn.cli import prepare; prepare(); " + CACHE,
}


@pytest.mark.parametrize("order", PREPARE)
def test_prepare_turns_the_cache_on_where_the_variable_points_else_in_the_home_directory(tmp_path, order):
    assert probe(PREPARE[order], JAX_COMPILATION_CACHE_DIR=str(tmp_path)) == ["True", str(tmp_path)]
    assert probe(PREPARE[order], HOME=str(tmp_path)) == ["True", str(tmp_path / ".cache" / "mad_gnn" / "xla")]


@pytest.mark.parametrize("order", PREPARE)
@pytest.mark.parametrize("inherited", [None, "/tmp/somewhere"])
def test_mad_gnn_cache_0_keeps_the_cache_off_even_with_an_inherited_directory(inherited, order):
    """A parent (a command, a script) passes its cache directory on in the environment; a child started
    with ``MAD_GNN_CACHE=0`` (a benchmark's cold start) must not use it."""
    env = {"MAD_GNN_CACHE": "0"} | ({"JAX_COMPILATION_CACHE_DIR": inherited} if inherited else {})
    enabled, _ = probe(PREPARE[order], **env)
    assert enabled == "False"


def test_importing_a_benchmark_keeps_an_inherited_cache_and_compile_cold_turns_it_off(tmp_path):
    """The benchmarks compile cold, but only when run (``compile_cold`` in their ``main``): a process
    that imports their functions keeps the cache it inherited (the suite's), and so keys its programs
    as the commands it shares the cache with do (whether the cache is on is part of the key)."""
    code = (
        "import experiments.benchmarks.flops, jax; c = jax.config; "
        "a = (c.jax_enable_compilation_cache, c.jax_compilation_cache_dir); "
        "from experiments.benchmarks import compile_cold; compile_cold(); "
        "print(*a, c.jax_enable_compilation_cache)"
    )
    assert probe(code, JAX_COMPILATION_CACHE_DIR=str(tmp_path)) == ["True", str(tmp_path), "False"]
    code = (
        "from mad_gnn.cli import prepare; prepare(); from experiments.benchmarks import compile_cold; compile_cold(); "
        + CACHE
    )
    assert probe(code, JAX_COMPILATION_CACHE_DIR=str(tmp_path))[0] == "False"


def _mains(package: str):
    """(module path, its ``main``'s first statement, whether it imports jax) for each script of ``package``."""
    for path in sorted((ROOT / "experiments" / package).glob("*.py")):
        tree = ast.parse(path.read_text())
        main = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main"]
        if main:
            jax = any(isinstance(n, ast.Import) and any(a.name == "jax" for a in n.names) for n in tree.body)
            yield path.relative_to(ROOT), ast.unparse(main[0].body[0]), jax


def test_each_script_sets_what_it_needs_at_the_start_of_its_main():
    """Nothing is set on import, so each script's ``main`` sets it first: the paper scripts and the
    probes as the commands do (``prepare``), the benchmarks that compute in their own process cold."""
    bad = [(str(p), first) for pkg in ("paper", "research") for p, first, _ in _mains(pkg) if first != "prepare()"]
    bad += [(str(p), first) for p, first, jax in _mains("benchmarks") if jax and first != "compile_cold()"]
    assert not bad, bad


# The scheduler flag set on importing mad_gnn, and the guard of the entry points (mad_gnn.xla), in
# fresh processes started without it: the suite's other XLA flags are kept, the flag and the opt-out go.
FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def without_the_flag(**env) -> dict:
    base = {k: v for k, v in os.environ.items() if k != "MAD_GNN_KEEP_XLA_FLAGS"}
    base["XLA_FLAGS"] = " ".join(f for f in base.get("XLA_FLAGS", "").split() if not f.startswith(FLAG))
    return {**base, **env}


def run_fresh(code: str, timeout: float = 300, **env) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=without_the_flag(**env),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


SMALL = (
    "from mad_gnn.policy import PolicyConfig, make_policy\n"
    "from envs import registry\n"
    "system = registry.get('navigation')\n"
    "env = system.params_class(max_agents=2, num_obstacles=0)\n"
    "config = PolicyConfig(gnn_attention_layers=1, msg_hidden_layers=0, mag_gnn_features=(16,), actor_mlp=(32,), "
    "critic_mlp=(32,))\n"
)


def test_importing_mad_gnn_sets_the_flag_and_a_vmapped_program_of_the_library_finishes():
    code = (
        "import os, mad_gnn\n" + SMALL + "import jax\n"
        "from mad_gnn.conformance import any_parameters\n"
        "from mad_gnn.rollout import rollout\n"
        "policy = make_policy(config, system.spec(env))\n"
        "params = any_parameters(policy, jax.random.PRNGKey(0))\n"
        "ret = jax.jit(jax.vmap(lambda k: rollout(system, env, policy, params, k, 2, length=10)[0].team_reward.sum()))\n"  # noqa: E501
        "print(ret(jax.random.split(jax.random.PRNGKey(1), 8)).shape)\n"
        "print(os.environ['XLA_FLAGS'])\n"
    )
    res = run_fresh(code)
    assert res.returncode == 0, res.stderr[-3000:]
    shape, flags = res.stdout.strip().splitlines()[-2:]
    assert shape == "(8,)" and FLAG + "=false" in flags.split()
    assert "--xla_backend_optimization_level=0" in flags.split()  # the other flags are kept


def test_a_backend_started_without_the_flag_is_refused_at_once_naming_the_fix():
    code = (
        "import jax\nprint(jax.numpy.ones(3).sum())\n" + SMALL + "try:\n    make_policy(config, system.spec(env))\n"
        "except RuntimeError as e:\n    print(e)\nelse:\n    print('built')\n"
    )
    res = run_fresh(code, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    message = res.stdout.strip().splitlines()[-1]
    assert message.startswith(
        f"mad_gnn.policy.make_policy: JAX's CPU backend started without {FLAG}=false in XLA_FLAGS"
    ), message
    for fix in (
        "hangs",
        "Import mad_gnn (or call mad_gnn.xla.use_safe_cpu_scheduler()) before JAX's first computation",
        f"XLA_FLAGS={FLAG}=false",
        "MAD_GNN_KEEP_XLA_FLAGS=1",
    ):
        assert fix in message, (fix, message)


def test_mad_gnn_keep_xla_flags_leaves_xla_flags_alone_and_turns_the_check_off():
    code = (
        "import os, jax\nprint(jax.numpy.ones(3).sum())\nimport mad_gnn\nprint(os.environ['XLA_FLAGS'])\n"
        + SMALL
        + "make_policy(config, system.spec(env))\nprint('built')\n"
    )
    env = without_the_flag()
    res = run_fresh(code, timeout=120, MAD_GNN_KEEP_XLA_FLAGS="1")
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-2:] == [env["XLA_FLAGS"], "built"]
    res = run_fresh(
        "import os, mad_gnn; print(os.environ.get('XLA_FLAGS', ''))", timeout=120, MAD_GNN_KEEP_XLA_FLAGS="1"
    )
    assert res.returncode == 0 and res.stdout.strip() == env["XLA_FLAGS"], res.stderr[-3000:]
