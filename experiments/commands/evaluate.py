"""Evaluate a trained run on other team sizes, as one vmapped program.

``mad-gnn evaluate --run runs/<name> --n 5 7 10 20 50 --episodes 100
[--env.comm-radius 0.25 --env.link-drop-prob 0.1]``

The system's parameters can be set apart from the run's (``--env.<field> value``, the flags of
``make train``): the policy does not depend on them. Other fields would change the trained
model and are refused.

Deterministic actions, disturbance on. Per N: mean and std of the team return per episode, the
goal-reach rate and collisions per agent, for every seed of the run (and their mean and std).
Prints a table and writes ``<run>/eval.json`` (or ``--out``).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from experiments.common import machine, print_table
from mad_gnn.cli import add_config_flags, config_overrides
from mad_gnn.evaluate import check_sizes, evaluate
from mad_gnn.run import load_run


def summarize_seeds(per_seed: list[dict], n: int) -> dict:
    """Across training seeds at team size ``n``: the mean of the per-seed mean returns and their std
    (Table 1's spread), the mean episode std, per-agent return, goal reach and collisions."""
    r = [ps[n] for ps in per_seed]
    means = np.array([x["return_mean"] for x in r])
    return {
        "N": n, "episodes": r[0]["episodes"], "seeds": len(r),
        "return_mean": float(means.mean()), "return_std_seeds": float(means.std()),
        "return_std_episodes": float(np.mean([x["return_std"] for x in r])),
        "return_per_agent": float(means.mean() / n),
        "return_per_agent_std_seeds": float(means.std() / n),
        "goal_reach_rate": float(np.mean([x["goal_reach_rate"] for x in r])),
        "collisions_per_agent": float(np.mean([x["collisions_per_agent"] for x in r])),
        "per_seed_return": [float(m) for m in means],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run directory (runs/<name>)")
    ap.add_argument("--n", type=int, nargs="+", default=[5, 7, 10])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1234, help="evaluation seed (independent of training seeds)")
    ap.add_argument("--chunk", type=int, default=64, help="episodes per vectorised chunk (memory bound)")
    ap.add_argument("--out", default=None)
    add_config_flags(ap)
    args = ap.parse_args(argv)
    env_overrides = config_overrides(args)
    bad = sorted(k for k in env_overrides if not k.startswith("env."))
    if bad:
        ap.error(f"--{bad[0].replace('_', '-')}: evaluation sets only the system's parameters (--env.*); "
                 "the other fields are the trained model's")
    try:
        config, state, step = load_run(args.run)
        config = config.replace(**env_overrides) if env_overrides else config
        check_sizes(config, args.n)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    per_seed = evaluate(config, state.params, args.n, args.episodes, seed=args.seed, chunk=args.chunk, stacked=True)
    rows = [summarize_seeds(per_seed, n) for n in args.n]
    wall = time.perf_counter() - t0
    print(f"{args.run} ({config.variant}, trained at N={config.num_agents}, update {step}, {config.num_seeds} seed(s)); "
          f"{args.episodes} episodes per N, deterministic, disturbance on; {wall:.0f} s"
          + (f"; scenario overrides {env_overrides}" if env_overrides else ""))
    print_table(rows, [("N", "N"), ("return_mean", "return"), ("return_std_episodes", "std (episodes)"),
                       ("return_std_seeds", "std (seeds)"), ("return_per_agent", "return/agent"),
                       ("goal_reach_rate", "goal reach"), ("collisions_per_agent", "collisions/agent")])
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.run) / "eval.json"
    out.write_text(json.dumps({"run": str(args.run), "variant": config.variant, "train_n": config.num_agents,
                               "update": step, "episodes": args.episodes, "seed": args.seed, "wall_s": wall,
                               "env_overrides": env_overrides,
                               "machine": machine(), "rows": rows, "per_seed": [list(ps.values()) for ps in per_seed]},
                              indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
