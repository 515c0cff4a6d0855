"""Training curves beside the original implementation's (``../shared/reference/authors_learning_curves.csv``).

``python -m experiments.paper.reference --run ~/runs/<name> [--run ...] [--variant mad_gnn [--variant ...]]
[--out fig.png]``

``--run paper:<variant>`` (e.g. ``paper:mad_gnn``) is that variant's finished paper run, read from
the compact curves the repository keeps (``experiments/results/paper_curves.json``), so a probe can
be drawn beside the paper's runs on a clone that has none of them.

For each run: the mean episode return (over its seeds) at the reference's checkpoints (the mean
of the updates within +-8k env steps of each point, as the reference's README), beside the
reference's mean over its seeds (one row per ``--variant``: MAD's, InforMARL's or both), and the
wall-clock minutes this run took to reach each point
and to first reach a return of +150 and +220 (its metrics' ``wall_time``). Draws both curves
against env steps. Prints a table; writes ``--json`` if given.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib

import numpy as np

from experiments.common import run_label
from mad_gnn.cli import prepare

REFERENCE = pathlib.Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "authors_learning_curves.csv"
POINTS = (32_000, 100_000, 200_000, 300_000, 500_000, 1_000_000, 1_500_000, 2_000_000)
WINDOW = 8_000
LEVELS = (150.0, 220.0)


def reference_curves(variant: str, path=REFERENCE):
    """{seed: (steps, returns)} of the reference's ``variant``."""
    if not pathlib.Path(path).exists():
        raise FileNotFoundError(f"reference curves not found at {path}; the checkout needs ../shared/ beside it")
    by_seed: dict = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            if row["variant"] == variant:
                by_seed.setdefault(row["seed"], []).append(
                    (int(row["env_steps"]), float(row["average_episode_reward"]))
                )
    return {s: tuple(np.array(v) for v in zip(*sorted(rows))) for s, rows in by_seed.items()}


PAPER_RUN = "paper:"
CURVES = pathlib.Path(__file__).resolve().parents[1] / "results" / "paper_curves.json"


def run_rows(run: str, curves=CURVES) -> list[dict]:
    """The metric rows of a run directory, or of ``paper:<variant>``'s kept curve."""
    if run.startswith(PAPER_RUN):
        from experiments.paper.curves import expand_curve, read_curves

        variant, kept = run[len(PAPER_RUN) :], read_curves(pathlib.Path(curves))
        if variant not in kept:
            raise ValueError(f"--run {run}: {curves} keeps the curves of {sorted(kept)}, not {variant!r}")
        return expand_curve(kept[variant])
    from mad_gnn.checkpoint import read_metrics  # wall_time counted across resumes

    rows = read_metrics(pathlib.Path(run).expanduser())
    if not rows:
        raise FileNotFoundError(f"no metrics in {run}")
    return rows


def run_curve(run, curves=CURVES):
    """(steps, mean return over seeds, wall seconds) per update of a run directory or of
    ``paper:<variant>``."""
    rows = run_rows(str(run), curves)
    steps = sorted({r["env_steps"] for r in rows})
    ret = np.array([np.mean([r["episode_return"] for r in rows if r["env_steps"] == s]) for s in steps])
    wall = np.array([max(r["wall_time"] for r in rows if r["env_steps"] == s) for s in steps])
    return np.array(steps), ret, wall


def at(steps, values, point):
    sel = np.abs(steps - point) <= WINDOW
    return float(values[sel].mean()) if sel.any() else float("nan")


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--run",
        action="append",
        required=True,
        help="a run directory, or paper:<variant> for a kept paper curve (repeatable)",
    )
    ap.add_argument(
        "--variant",
        action="append",
        choices=["mad_gnn", "no_stability"],
        help="whose reference curve to draw (repeatable; default mad_gnn)",
    )
    ap.add_argument("--out", default=None, help="figure path (PNG)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    variants = list(dict.fromkeys(args.variant or ["mad_gnn"]))
    refs = {v: reference_curves(v) for v in variants}
    refs_at = {
        v: {p: float(np.mean([at(s, r, p) for s, r in ref.values()])) for p in POINTS} for v, ref in refs.items()
    }
    # "variant"/"reference": the first one, as the JSON had before references became repeatable
    result = {"variant": variants[0], "reference": refs_at[variants[0]], "references": refs_at, "runs": {}}
    header = "| run | " + " | ".join(f"{p // 1000}k" for p in POINTS) + " | min to +150 | min to +220 |"
    print(header)
    print("|" + "---|" * (len(POINTS) + 3))
    for v, ref_at in refs_at.items():
        name = "reference" if len(variants) == 1 else f"reference {v}"
        print(f"| {name} | " + " | ".join(f"{ref_at[p]:+.0f}" for p in POINTS) + " | | |")
    curves = {run: run_curve(run) for run in args.run}  # each run's metrics read once, for the table and the figure
    for run, (steps, ret, wall) in curves.items():
        vals = {p: at(steps, ret, p) for p in POINTS}
        reach = {}
        for level in LEVELS:
            hit = np.nonzero(ret >= level)[0]
            reach[level] = float(wall[hit[0]] / 60) if len(hit) else None
        result["runs"][run if run.startswith(PAPER_RUN) else run_label(run)] = {
            "at": vals,
            "minutes_to": reach,
            "final_steps": int(steps[-1]),
            "minutes": float(wall[-1] / 60),
        }
        fmt = lambda v: "" if not np.isfinite(v) else f"{v:+.0f}"  # noqa: E731
        mins = lambda v: "not reached" if v is None else f"{v:.1f}"  # noqa: E731
        print(
            f"| {pathlib.Path(run).name} | "
            + " | ".join(fmt(vals[p]) for p in POINTS)
            + f" | {mins(reach[150.0])} | {mins(reach[220.0])} |"
        )
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for (v, ref), style in zip(refs.items(), ("-", "--")):
            for i, (s, r) in enumerate(ref.values()):
                ax.plot(
                    s,
                    r,
                    color="0.6",
                    lw=0.8,
                    ls=style,
                    label=(f"reference {v} seeds" if len(refs) > 1 else "reference seeds") if i == 0 else None,
                )
        for run, (steps, ret, _) in curves.items():
            ax.plot(steps, ret, lw=1.5, label=pathlib.Path(run).name)
        ax.set_xlabel("env steps")
        ax.set_ylabel("mean episode return")
        ax.set_title(f"{', '.join(variants)}: this project against the original implementation")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.out, dpi=110)
        print(f"wrote {args.out}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
