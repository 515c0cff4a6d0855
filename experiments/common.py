"""What every kind of script shares: where results go, how results name a run, the machine a
number was measured on, JSON and Markdown-table output."""

from __future__ import annotations

import argparse
import json
import pathlib
import shlex

from mad_gnn.cli.output import machine, print_table  # noqa: F401 - the scripts' reports use them too

RESULTS = pathlib.Path(__file__).resolve().parent / "results"
REPO = RESULTS.parents[1]


def run_label(run_dir) -> str:
    """How results name a run: its path inside the repository (a shipped checkpoint), else the run
    directory's name, never a machine's absolute path (results regenerate the same anywhere)."""
    path = pathlib.Path(run_dir).expanduser().resolve()
    try:
        return path.relative_to(REPO).as_posix()
    except ValueError:
        return path.name


def labelled_flags(text: str, option: str, reserved=()) -> tuple[str, list[str]]:
    """``"LABEL='--flag value ...'"`` (a benchmark's side or config) -> ``(LABEL, [flags])``; empty
    flags are the defaults. An ``argparse`` type: a bad one is reported naming ``option``."""
    label, sep, flags = text.partition("=")
    if not sep or not label or label in reserved:
        taken = f" (LABEL not {' or '.join(reserved)})" if reserved else " (empty flags: the defaults)"
        raise argparse.ArgumentTypeError(f"{option} {text!r}: expected LABEL='--flag value ...'{taken}")
    return label, shlex.split(flags)


def write_json(name: str, payload: dict, out: str | None = None) -> pathlib.Path:
    path = pathlib.Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2))
    return path


def write_report(out: pathlib.Path, stem: str, doc: dict, markdown: str) -> None:
    """``<out>/<stem>.json`` (``doc``) and ``<out>/<stem>.md`` (``markdown``), and the markdown printed."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / f"{stem}.md").write_text(markdown)
    print(markdown)
