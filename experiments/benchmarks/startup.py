"""How long the training command takes to its first update, with the persistent compilation cache
cold (a first run on a machine) and warm (every later run of the same program).

``python -m experiments.benchmarks.startup [--system navigation] [--n 5] [--seeds 1] [--repeats 2]``
(``make bench-startup``)

Each repeat runs ``mad-gnn train`` twice as a subprocess with a new, empty cache directory: the
first run compiles and fills it, the second loads from it. Both train one update of the default
configuration. Reported: the run's own ``wall_time`` at update 1 (``metrics.jsonl``: the trainer
built, traced, compiled or loaded, and one update run) and the whole process's wall time (Python
and JAX imports included), medians over repeats, and their cold/warm ratio.
Writes ``experiments/results/bench_startup.json``.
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

from experiments.common import machine, print_table, write_json


def one_run(runs: pathlib.Path, name: str, cache: pathlib.Path, argv: list[str]) -> dict:
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "MAD_GNN_CACHE": "1"}
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-m", "mad_gnn", "train", *argv, "--runs-dir", str(runs), "--name", name],
        env=env,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"mad-gnn train failed ({res.returncode}):\n{res.stderr[-3000:]}")
    rows = [json.loads(line) for line in (runs / name / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return {"first_update_s": max(r["wall_time"] for r in rows if r["update"] == 1), "process_s": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", default="navigation")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from mad_gnn.config import TrainConfig

    steps = TrainConfig(system=args.system).steps_per_update  # one update of the default configuration
    train = [
        "--system",
        args.system,
        "--n",
        str(args.n),
        "--seeds",
        str(args.seeds),
        "--total-env-steps",
        str(steps),
        "--checkpoint-every",
        "1",
        "--no-progress",
    ]
    runs = {"cold": [], "warm": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            cache = pathlib.Path(tmp) / f"cache{r}"
            for kind in ("cold", "warm"):
                runs[kind].append(one_run(pathlib.Path(tmp) / "runs", f"{kind}{r}", cache, train))
                print(f"repeat {r}, {kind} cache: {runs[kind][-1]}", flush=True)
    med = {
        k: {m: float(np.median([x[m] for x in v])) for m in ("first_update_s", "process_s")} for k, v in runs.items()
    }
    rows = [{"cache": k, **med[k]} for k in ("cold", "warm")]
    rows.append(
        {"cache": "cold / warm", **{m: med["cold"][m] / med["warm"][m] for m in ("first_update_s", "process_s")}}
    )
    print_table(
        rows,
        [("cache", "cache"), ("first_update_s", "s to update 1 (run's wall_time)"), ("process_s", "s, whole process")],
    )
    path = write_json(
        "bench_startup",
        {
            "machine": machine(),
            "date": time.strftime("%Y-%m-%d"),
            "config": {"system": args.system, "n": args.n, "seeds": args.seeds, "env_steps": steps},
            "median": med,
            "runs": runs,
        },
        args.out,
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
