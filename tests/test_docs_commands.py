"""The documentation's shell commands are ones the code accepts: every command line in a ```bash
block (or a ``$ `` line of a plain or text block) of README.md, docs/ and .runs-in-flight/README.md is
parsed as its program would parse it, without running it.

* ``mad-gnn <command> ...`` and ``python -m <module> ...``: the module's ``main`` runs up to its
  argument parser, which must accept the line (a flag, subcommand or choice the code does not
  have fails here);
* ``make <targets> VAR=...``: ``make -n`` must know the targets, and every ``python -m`` line it
  would run is parsed as above.

Shell variables (``$ID``, ``$i``) stand for a number. Lines that are only shell (loops, ``ssh``
with the command quoted) are searched for commands inside them."""

import argparse
import importlib
import os
import pathlib
import re
import shlex
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / ".runs-in-flight" / "README.md"]
FENCE = re.compile(r"^\s*```(\w*)")


class Parsed(Exception):
    """Raised by the patched parser once it has accepted the arguments."""


def command_lines(page: pathlib.Path) -> list[str]:
    """The command lines of a page's shell blocks, continuation lines joined."""
    lines, lang, out = page.read_text().splitlines(), None, []
    for line in lines:
        m = FENCE.match(line)
        if m:
            lang = None if lang is not None else m.group(1)
            continue
        if lang in ("bash", "sh"):
            out.append(line)
        elif lang in ("", "text", "console") and line.lstrip().startswith("$ "):
            out.append(line.lstrip()[2:])
        elif lang is not None:
            out.append("")  # a block's other lines end a continuation
    joined, cur = [], ""
    for line in out:
        if line.rstrip().endswith("\\"):
            cur += line.rstrip()[:-1] + " "
            continue
        joined.append(cur + line)
        cur = ""
    return [j.strip() for j in joined if j.strip() and not j.strip().startswith("#")]


def _tokens(line: str) -> list[str]:
    line = re.sub(r"\$\{[^}]*\}|\$\w+", "0", line)  # a shell variable stands for a number
    return [t for t in shlex.split(line, comments=True) if t not in ("&", ";")]


def programs(line: str) -> list[tuple[str, list[str]]]:
    """``(module, argv)`` of every Python program the line starts, and ``("make", argv)``."""
    found = []
    toks = _tokens(line)
    for i, t in enumerate(toks):
        if t == "make" and i == 0:
            found.append(("make", toks[1:]))
            break
        if os.path.basename(t) == "mad-gnn" and (i == 0 or toks[i - 1] != "cd"):
            found.append(("mad_gnn", toks[i + 1 :]))
            break
        if t == "-m" and i > 0 and "python" in toks[i - 1]:
            found.append((toks[i + 1], toks[i + 2 :]))
            break
        if " " in t and ("mad-gnn" in t or "python -m" in t):  # a quoted command (ssh "...")
            found += programs(t)
    return found


def check_parses(module: str, argv: list[str], monkeypatch) -> None:
    if module == "pytest":
        return
    original = argparse.ArgumentParser.parse_args

    def parse_and_stop(self, args=None, namespace=None):
        raise Parsed(original(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_and_stop)
    main = importlib.import_module("mad_gnn.cli" if module == "mad_gnn" else module).main
    try:
        main(list(argv))
    except Parsed:
        return
    except SystemExit as e:  # --help exits 0 once it has printed; a bad argument exits 2
        assert e.code == 0, f"python -m {module} {shlex.join(argv)}: the parser refused it (exit {e.code})"
        return
    raise AssertionError(f"python -m {module} {shlex.join(argv)} returned without parsing its arguments")


def check_make(argv: list[str], monkeypatch) -> None:
    res = subprocess.run(
        ["make", "-n", *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env={**os.environ, "HOME": os.environ.get("HOME", "/tmp")},
    )
    assert res.returncode == 0, f"make {shlex.join(argv)}: {res.stderr.strip()}"
    for line in res.stdout.splitlines():
        if "for " in line or "pip install" in line:  # a loop over variants; the set-up's own install
            continue
        for module, args in programs(line):
            if module != "make":
                check_parses(module, args, monkeypatch)


CASES = [(p, line) for p in PAGES if p.exists() for line in command_lines(p) if programs(line)]


@pytest.mark.parametrize("page,line", CASES, ids=[f"{p.name}: {line[:60]}" for p, line in CASES])
def test_documented_command_is_accepted(page, line, monkeypatch, capsys):
    for module, argv in programs(line):
        if module == "make":
            check_make(argv, monkeypatch)
        else:
            check_parses(module, argv, monkeypatch)


def test_every_page_with_shell_blocks_has_its_commands_found():
    pages = {p.name for p, _ in CASES}
    assert {"README.md", "training.md", "cluster.md", "runs.md", "robustness.md", "reproducing.md"} <= pages


def test_a_flag_the_code_does_not_have_is_caught(monkeypatch, capsys):
    with pytest.raises(AssertionError, match="refused"):
        check_parses("mad_gnn", ["train", "--no-such-flag", "1"], monkeypatch)
    with pytest.raises(AssertionError, match="No rule to make target"):
        check_make(["no-such-target"], monkeypatch)
