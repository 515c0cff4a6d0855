"""Train a policy: ``python -m experiments.train --n 5 --seeds 3 [--variant no_stability] [--lr 3e-4 ...]``.

Writes ``runs/<name>/``: config.json, metrics.jsonl, checkpoints/, learning_curve.png (and
tensorboard/ if tensorboardX is installed). ``--resume`` continues a killed run from its last
checkpoint. Every field of ``TrainConfig`` (and of its ``env.`` and ``policy.`` parts) is a flag.
"""
from __future__ import annotations

import argparse
import sys
import time

import jax

from mad_gnn.checkpoint import CheckpointError, read_config
from mad_gnn.cli import add_config_flags, config_from_args
from mad_gnn.config import TrainConfig
from mad_gnn.run import train_run


def build_config(args) -> TrainConfig:
    flat = {}
    if args.n is not None:
        flat["num_agents"] = args.n
        if getattr(args, "cfg:env.max_agents") is None:
            flat["env.max_agents"] = args.n
    if args.seeds is not None:
        flat["num_seeds"] = args.seeds
    base = TrainConfig().replace(**flat) if flat else TrainConfig()
    return config_from_args(args, base)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=None, help="team size to train on (sets num_agents and env.max_agents)")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds, vmapped in one program")
    ap.add_argument("--name", default=None, help="run name (default <variant>_n<N>_s<seeds>)")
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--resume", action="store_true", help="continue runs/<name> from its last checkpoint")
    ap.add_argument("--no-progress", action="store_true")
    add_config_flags(ap)
    args = ap.parse_args(argv)
    try:
        config = build_config(args)
        name = args.name or f"{config.variant}_n{config.num_agents}_s{config.num_seeds}"
        run_dir = f"{args.runs_dir}/{name}"
        if args.resume:
            try:  # resume keeps the saved config, with this command line's flags on top
                config = config_from_args(args, read_config(run_dir).replace(
                    **({"num_seeds": args.seeds} if args.seeds else {})))
            except CheckpointError:
                pass
    except ValueError as e:
        ap.error(str(e))
    dev = jax.devices()[0]
    print(f"run {run_dir}: {config.variant}, N={config.num_agents}, {config.num_seeds} seed(s), "
          f"{config.num_updates} updates x {config.steps_per_update} env steps, on {len(jax.devices())} x "
          f"{getattr(dev, 'device_kind', dev.platform)}", flush=True)
    t0 = time.perf_counter()
    try:
        _, rows = train_run(config, run_dir, resume=args.resume, progress=not args.no_progress)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    last = [r for r in rows if r["update"] == rows[-1]["update"]] if rows else []
    if last:
        mean = sum(r["episode_return"] for r in last) / len(last)
        print(f"done in {time.perf_counter() - t0:.0f} s: final episode return {mean:.2f} (mean over seeds); "
              f"see {run_dir}/learning_curve.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
