"""`make bench-time-to-return`: wall time for one seed to reach a team return, compiles included.

A training setting is judged by the wall time it takes to reach a return, not by env steps alone:
a schedule that learns less per step can still get there sooner. For every ``--config`` (a label
and the ``mad-gnn train`` flags that differ from the defaults), ``mad-gnn train --seeds 1`` runs as
a fresh process with the compilation cache off, so the compile is counted as a first run pays it,
and is stopped once an update's mean team return reaches ``--target``. With ``--rounds`` > 1 the
configs run interleaved (a, b, a, b, ...), so that the machine's slow spells fall on all of them.
Run it with nothing else running.

Reported per run: the update and env steps at which the target was first reached, and the minutes
to it: the run's ``wall_time`` at that update (``metrics.jsonl``, counted from the trainer's start:
building, tracing and compiling included), plus the process's start-up before it (Python and JAX
imports). The trainer logs once per segment of ``--segment`` updates, so an update's time is
placed by the segment's own time per update (the first segment's compile counted whole).
Writes experiments/results/time_to_return.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

from experiments.common import labelled_flags, machine, print_table, write_json

ROOT = pathlib.Path(__file__).resolve().parents[2]


def first_reach(rows: list[dict], target: float):
    """(the first row whose return reaches ``target``, its seconds), or None.

    The trainer logs one row per update (one seed) at the end of each segment, with the segment's
    end time; an update inside a segment is placed by the segment's own time per update (the first
    segment, which holds the compile, is counted whole)."""
    segments = []  # (end time, rows): consecutive rows that share one wall_time
    for r in rows:
        if segments and segments[-1][0] == r["wall_time"]:
            segments[-1][1].append(r)
        else:
            segments.append((r["wall_time"], [r]))
    prev_end = None
    for end, seg in segments:
        for i, r in enumerate(seg):
            if r["episode_return"] >= target:
                t = end if prev_end is None else prev_end + (end - prev_end) * (i + 1) / len(seg)
                return r, t
        prev_end = end
    return None


def run_one(label: str, flags: list[str], args, tmp: pathlib.Path) -> dict:
    runs = tmp / f"{label}_{time.monotonic_ns()}"
    cmd = [
        sys.executable,
        "-m",
        "mad_gnn",
        "train",
        "--n",
        str(args.n),
        "--seeds",
        "1",
        "--runs-dir",
        str(runs),
        "--name",
        "run",
        "--no-progress",
        "--total-env-steps",
        str(args.max_env_steps),
        "--checkpoint-every",
        str(args.segment),
        "--keep-checkpoints",
        "1",
        "--system",
        args.system,
        *flags,
    ]
    # a cold start: MAD_GNN_CACHE=0 turns the persistent compilation cache off (mad_gnn.xla)
    env = {**os.environ, "MAD_GNN_CACHE": "0", "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    metrics = runs / "run" / "metrics.jsonl"
    startup = None  # process start to the trainer's t = 0
    reached = None
    rows = []
    while True:
        done = proc.poll() is not None
        if metrics.exists():
            rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
            if rows and startup is None:
                # the first segment's end in process time, less its wall_time: the start-up before the trainer
                startup = (time.perf_counter() - t0) - rows[0]["wall_time"]
            reached = first_reach(rows, args.target)
        if reached or done:
            break
        time.sleep(1.0)
    if proc.poll() is None:
        proc.terminate()
    _, err = proc.communicate()
    if not reached and proc.returncode not in (0, -15):
        raise SystemExit(f"{label}: mad-gnn train failed ({proc.returncode}):\n{err[-3000:]}")
    out = {
        "label": label,
        "flags": " ".join(flags),
        "reached": bool(reached),
        "startup_s": startup,
        "updates_run": max((r["update"] for r in rows), default=0),
    }
    if reached:
        r, t = reached
        out.update(update=r["update"], env_steps=r["env_steps"], trainer_s=t, minutes=(t + (startup or 0.0)) / 60)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--config",
        action="append",
        type=lambda t: labelled_flags(t, "--config"),
        dest="configs",
        help="LABEL='--update-epochs 2 ...' (repeatable; default: the defaults alone, as 'default=')",
    )
    ap.add_argument("--target", type=float, default=220.0, help="mean team return of one update")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--system", default="navigation")
    ap.add_argument("--max-env-steps", type=int, default=960_000, help="give up after this many env steps")
    ap.add_argument("--segment", type=int, default=2, help="updates per logged segment (--checkpoint-every)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    configs = args.configs or [("default", [])]
    if len({c[0] for c in configs}) != len(configs):
        ap.error("--config labels must differ")
    rows = []
    with tempfile.TemporaryDirectory(prefix="mad_gnn_ttr_") as tmp:
        for r in range(args.rounds):
            for label, flags in configs:
                rows.append({**run_one(label, flags, args, pathlib.Path(tmp)), "round": r + 1})
                x = rows[-1]
                print(
                    f"{label} round {r + 1}: "
                    + (
                        f"{args.target:+.0f} at update {x['update']} "
                        f"({x['env_steps']:,} env steps) after {x['minutes']:.2f} min"
                        if x["reached"]
                        else f"not reached in {x['updates_run']} updates"
                    ),
                    flush=True,
                )
                write_json(
                    "time_to_return",
                    {
                        "machine": machine(),
                        "target": args.target,
                        "n": args.n,
                        "system": args.system,
                        "rows": rows,
                        "complete": False,
                    },
                    args.out,
                )
    summary = []
    for label, flags in configs:
        mine = [x for x in rows if x["label"] == label and x["reached"]]
        summary.append(
            {
                "label": label,
                "flags": " ".join(flags) or "(defaults)",
                "reached": f"{len(mine)}/{args.rounds}",
                "minutes": float(np.median([x["minutes"] for x in mine])) if mine else float("nan"),
                "env_steps": float(np.median([x["env_steps"] for x in mine])) if mine else float("nan"),
            }
        )
    print(f"\nmachine: {machine()}")
    print_table(
        summary,
        [
            ("label", "config"),
            ("flags", "flags"),
            ("reached", "reached"),
            ("env_steps", f"env steps to {args.target:+.0f}"),
            ("minutes", "minutes (compile included)"),
        ],
    )
    print(
        f"wrote {write_json('time_to_return', {'machine': machine(), 'target': args.target, 'n': args.n, 'system': args.system, 'rows': rows, 'summary': summary, 'complete': True}, args.out)}"  # noqa: E501
    )


if __name__ == "__main__":
    main()
