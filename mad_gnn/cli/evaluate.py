"""Evaluate a trained run on other team sizes, as one vmapped program.

``mad-gnn evaluate --run runs/<name> --n 5 7 10 20 50 --episodes 100
[--controller base] [--env.comm-radius 0.25 --env.link-drop-prob 0.1]``

The system's parameters can be set apart from the run's (``--env.<field> value``, the flags of
``make train``): the policy does not depend on them. Other fields would change the trained
model and are refused.

Deterministic actions, disturbance on. Per N, for every system: the team return per episode (its
mean, its std over episodes and over the run's seeds), the return per agent, the share of episodes
that converged (final error state below 5% of the initial one) and the mean and worst final/initial
error ratio, and the settling time (the steps after which the error stays below 5%); then the
system's own episode metrics (navigation: goal reach and collisions per
agent; the power grid: the largest frequency deviation). Prints a table and writes
``<run>/eval.json`` (or ``--out``).

``--controller base`` evaluates the base controller alone (``u = u_base``) on the same episodes as
the policy (the same ``--seed`` gives the same starts and disturbances), in the same format, and
writes ``<run>/eval_base.json``; a system may offer more references by name (the power grid:
``lqr``, ``monotone``), listed below.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from envs import registry
from mad_gnn.cli import prepare
from mad_gnn.cli.flags import add_config_flags, config_overrides
from mad_gnn.cli.output import machine, print_table

FIXED_COLUMNS = [
    ("N", "N"),
    ("return_mean", "return"),
    ("return_std_episodes", "std (episodes)"),
    ("return_std_seeds", "std (seeds)"),
    ("return_per_agent", "return/agent"),
    ("converged", "converged"),
    ("error_ratio_mean", "error ratio"),
    ("error_ratio_max", "worst ratio"),
    ("settling_steps", "settling steps"),
]
NOT_SHOWN = {"seeds", "episodes", "per_seed_return", "return_per_agent_std_seeds"}


def run_system(argv) -> str | None:
    """The system recorded in the config.json of ``--run`` (read before the parser is built: its
    ``--env.*`` flags and its reference controllers depend on it)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--run", default=None)
    run = pre.parse_known_args(argv)[0].run
    try:
        return json.loads((pathlib.Path(run) / "config.json").read_text())["system"]
    except (TypeError, OSError, ValueError, KeyError):
        return None  # no run given, or a damaged one: loading it reports that


def controllers_help(system_names) -> str:
    from mad_gnn.evaluate import reference_controllers

    lines = ["reference controllers (--controller NAME):"]
    for name in system_names:
        try:
            refs = reference_controllers(registry.get(name))
        except (ImportError, ValueError, TypeError):
            continue
        for ref_name, ref in refs.items():
            lines.append(f"  {registry.get(name).name or name}: {ref_name:<10} {ref.description}")
    return "\n".join(lines)


def columns(rows: list[dict]) -> list[tuple[str, str]]:
    """The table's columns: the ones every system has, then the system's own metrics."""
    fixed = {k for k, _ in FIXED_COLUMNS}
    own = [k for k in rows[0] if k not in fixed and k not in NOT_SHOWN]
    return FIXED_COLUMNS + [(k, k.replace("_", " ")) for k in own]


def main(argv=None):
    prepare()
    argv = list(sys.argv[1:] if argv is None else argv)
    recorded = run_system(argv)
    shown = registry.names() if recorded is None else [recorded]
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=controllers_help(shown)
    )
    ap.add_argument("--run", required=True, help="run directory (runs/<name>)")
    ap.add_argument("--n", type=int, nargs="+", default=[5, 7, 10])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1234, help="evaluation seed (independent of training seeds)")
    ap.add_argument(
        "--chunk",
        type=int,
        default=None,
        help="episodes per vectorised chunk (default: from the graph's size, mad_gnn.evaluate.episodes_per_batch)",
    )
    ap.add_argument(
        "--controller",
        default=None,
        metavar="NAME",
        help="evaluate a reference controller instead of the policy, on the same episodes: base "
        "(the base controller alone) or one of the system's (listed below)",
    )
    ap.add_argument("--out", default=None)
    try:
        add_config_flags(ap, systems=[recorded] if recorded else [])
    except (ValueError, TypeError) as e:  # the run's own system cannot be loaded
        print(f"error: the run's system: {e}", file=sys.stderr)
        return 2
    args = ap.parse_args(argv)
    env_overrides = config_overrides(args)
    bad = sorted(k for k in env_overrides if not k.startswith("env."))
    if bad:
        ap.error(
            f"--{bad[0].replace('_', '-')}: evaluation sets only the system's parameters (--env.*); "
            "the other fields are the trained model's"
        )

    from mad_gnn.evaluate import check_sizes, evaluate, reference_controller, summarize_seeds
    from mad_gnn.run import load_run

    try:
        config, state, step = load_run(args.run)
        config = config.replace(**env_overrides) if env_overrides else config
        if args.controller is None:
            check_sizes(config, args.n)
        else:
            reference_controller(config.network_system, args.controller)
    except ValueError as e:  # CheckpointError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    per_seed = evaluate(
        config,
        state.params,
        args.n,
        args.episodes,
        seed=args.seed,
        chunk=args.chunk,
        stacked=True,
        controller=args.controller,
    )
    rows = [summarize_seeds(per_seed, n) for n in args.n]
    wall = time.perf_counter() - t0
    who = (
        f"{config.variant}, trained at N={config.num_agents}, update {step}, {config.num_seeds} seed(s)"
        if args.controller is None
        else f"controller {args.controller!r} on the run's scenario"
    )
    print(
        f"{args.run} ({who}); system {config.network_system.name}; {args.episodes} episodes per N, deterministic, "
        f"disturbance on, seed {args.seed}; {wall:.0f} s"
        + (f"; scenario overrides {env_overrides}" if env_overrides else "")
    )
    print_table(rows, columns(rows))
    default = "eval.json" if args.controller is None else f"eval_{args.controller}.json"
    out = pathlib.Path(args.out) if args.out else pathlib.Path(args.run) / default
    out.write_text(
        json.dumps(
            {
                "run": str(args.run),
                "system": config.system,
                "variant": config.variant,
                "controller": args.controller or "policy",
                "train_n": config.num_agents,
                "update": step,
                "episodes": args.episodes,
                "seed": args.seed,
                "wall_s": wall,
                "env_overrides": env_overrides,
                "machine": machine(),
                "rows": rows,
                "per_seed": [list(ps.values()) for ps in per_seed],
            },
            indent=2,
        )
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
