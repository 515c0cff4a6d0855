"""`make bench-host`: what a training run spends on the host, outside its compiled segments.

``python -m experiments.benchmarks.host [--n 5] [--seeds 1] [--repeats 5]``

- **import**: a fresh ``python -c "import mad_gnn.cli.train"`` (what every command and
  every subprocess of the tests pays before its first line runs);
- **checkpoint**: one ``checkpoint.Saver.save`` of a fresh trainer state of ``--seeds`` seeds at N
  = ``--n``, written in the foreground (``background=False``, the whole write) and in the
  background (what the training loop waits for; the write goes on while the next segment trains);
- **plot**: one redraw of ``learning_curve.png`` from 80 updates' metrics.

Medians over ``--repeats``. Writes ``experiments/results/bench_host.json``.
"""

from __future__ import annotations

import argparse
import pathlib
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmarks import compile_cold
from experiments.common import machine, print_table, write_json
from mad_gnn import checkpoint as ckpt
from mad_gnn.config import TrainConfig
from mad_gnn.ppo import make_trainer
from mad_gnn.run import curve_metrics, plot_learning_curve

ROOT = pathlib.Path(__file__).resolve().parents[2]


def seconds(fn, repeats: int) -> list[float]:
    out = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i)
        out.append(time.perf_counter() - t0)
    return out


def main(argv=None):
    compile_cold()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    imports = seconds(
        lambda _: subprocess.run([sys.executable, "-c", "import mad_gnn.cli.train"], cwd=ROOT, check=True), args.repeats
    )
    trainer = make_trainer(TrainConfig(num_agents=args.n))
    state = jax.block_until_ready(
        jax.jit(jax.vmap(trainer.init))(
            jax.random.split(jax.random.PRNGKey(0), args.seeds), jnp.full((args.seeds,), args.n, jnp.int32)
        )
    )
    curves = curve_metrics(TrainConfig(num_agents=args.n))
    rows = [
        {"update": u, "seed": 0, "env_steps": 3200 * u, "wall_time": 2.0 * u, **{k: float(np.sin(u)) for k in curves}}
        for u in range(1, 81)
    ]
    with tempfile.TemporaryDirectory(prefix="mad_gnn_host_") as tmp:
        tmp = pathlib.Path(tmp)
        with ckpt.Saver(tmp / "fg", keep=1, background=False) as fg:
            foreground = seconds(lambda i: fg.save(i + 1, state), args.repeats)
        with ckpt.Saver(tmp / "bg", keep=1) as bg:
            background = []
            for i in range(args.repeats):
                t0 = time.perf_counter()
                bg.save(i + 1, state)
                background.append(time.perf_counter() - t0)
                time.sleep(2.0)  # a segment training while the write goes on
        plot_learning_curve(rows, tmp / "warm.png", metrics=curves)  # pyplot's import, once per process
        plots = seconds(lambda _: plot_learning_curve(rows, tmp / "lc.png", title="x", metrics=curves), args.repeats)
    state_mb = sum(x.nbytes for x in jax.tree.leaves(state)) / 1e6
    table = [
        {"what": "import mad_gnn.cli.train (fresh process)", "s": float(np.median(imports))},
        {"what": f"checkpoint of {state_mb:.2f} MB, foreground (the whole write)", "s": float(np.median(foreground))},
        {"what": "checkpoint, background (what the loop waits for)", "s": float(np.median(background))},
        {"what": "learning_curve.png redraw, 80 updates", "s": float(np.median(plots))},
    ]
    print(f"machine: {machine()}")
    print_table(table, [("what", "host work"), ("s", "s (median)")])
    path = write_json(
        "bench_host",
        {
            "machine": machine(),
            "date": time.strftime("%Y-%m-%d"),
            "n": args.n,
            "seeds": args.seeds,
            "state_mb": state_mb,
            "repeats": args.repeats,
            "rows": table,
            "raw": {"import": imports, "foreground": foreground, "background": background, "plot": plots},
        },
        args.out,
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
