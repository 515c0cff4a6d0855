"""`make bench-train`: env steps per second of the full training loop (rollout + PPO update).

For each graph mode, N and seed count, the program that ``make train`` runs
(``mad_gnn.run.programs(config).segment``: vmapped over seeds, unbatched for one seed) over
``--updates`` updates is compiled (timed separately) and then timed by median over ``--repeats`` calls.
Throughput counts the env steps of all seeds. Both graph modes (``policy.graph`` = scene, ego) run
in the same invocation, so their ratio is measured on the same machine at the same time.
``--system`` picks the network system (default navigation), ``--capacity`` the graph paths (0 dense,
K the large-network mode) and ``--constant-density`` navigation's growing world. Prints a table, writes
experiments/results/bench_train.json (``bench_train_<system>.json`` for another system).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmarks import compile_cold
from experiments.benchmarks.timing import time_median
from experiments.common import machine, print_table, write_json
from mad_gnn.config import TrainConfig
from mad_gnn.run import programs


def main(argv=None):
    compile_cold()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[5, 10])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--updates", type=int, default=1, help="updates per timed call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--variant", default="mad_gnn")
    ap.add_argument("--graph", nargs="+", default=["scene", "ego"], choices=["scene", "ego"])
    ap.add_argument("--ego-max-n", type=int, default=5, help="the ego mode runs only at N <= this (it is slow)")
    ap.add_argument("--ego-max-seeds", type=int, default=1, help="and only with at most this many seeds")
    ap.add_argument("--num-envs", type=int, default=None)
    ap.add_argument("--update-epochs", type=int, default=None)
    ap.add_argument("--num-minibatches", type=int, default=None)
    ap.add_argument("--system", default="navigation", help="the network system (envs.registry)")
    ap.add_argument(
        "--capacity",
        type=int,
        nargs="+",
        default=[0],
        help="graph paths: 0 the dense one, K > 0 the large-network mode (env.neighbour_capacity K)",
    )
    ap.add_argument(
        "--constant-density",
        action="store_true",
        help="navigation's world grown with sqrt(N) and its obstacles with N (envs.navigation.constant_density)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    name = "bench_train" if args.system == "navigation" else f"bench_train_{args.system}"
    if args.constant_density:
        name += "_constant_density"
    rows = []
    for n in args.n:
        for graph, capacity in ((g, c) for g in args.graph for c in args.capacity):
            over = {
                "system": args.system,
                "num_agents": n,
                "env.max_agents": n,
                "variant": args.variant,
                "policy.graph": graph,
            }
            if capacity:
                over["env.neighbour_capacity"] = capacity
            if args.constant_density:
                from envs.navigation import EnvParams, constant_density

                grown = constant_density(EnvParams(), n)
                over.update({f"env.{f}": getattr(grown, f) for f in ("world_size", "num_obstacles", "goal_spread")})
            for k in ("num_envs", "update_epochs", "num_minibatches"):
                if getattr(args, k) is not None:
                    over[k] = getattr(args, k)
            config = TrainConfig().replace(**over)
            path = f"lists, K = {capacity}" if capacity else "dense"
            for s in args.seeds:
                if graph == "ego" and (n > args.ego_max_n or s > args.ego_max_seeds):
                    print(
                        f"graph=ego N={n} seeds={s}: skipped (--ego-max-n {args.ego_max_n}, "
                        f"--ego-max-seeds {args.ego_max_seeds})",
                        flush=True,
                    )
                    continue
                # the program `make train` runs (mad_gnn.run.programs: one seed runs unbatched)
                _, init, segment = programs(config)
                state = init(jax.random.split(jax.random.PRNGKey(0), s), jnp.full((s,), n, jnp.int32))
                rids = jnp.arange(s)
                t0 = time.perf_counter()
                active = np.int32(args.updates)  # all of them, as `make train` runs every full segment
                compiled = (
                    segment(args.updates).lower(state, rids, active).compile()
                )  # compile time apart from run time
                compile_s = time.perf_counter() - t0
                _, med, runs = time_median(
                    lambda st: compiled(st, rids, active)[1]["episode_return"], state, repeats=args.repeats
                )
                steps = s * args.updates * config.steps_per_update
                rows.append(
                    {
                        "graph": graph,
                        "path": path,
                        "N": n,
                        "seeds": s,
                        "env_steps_per_s": steps / med,
                        "s_per_update": med / args.updates,
                        "compile_s": compile_s,
                        "runs_s": runs,
                        "min_2M_steps_per_seed": config.total_env_steps / (steps / med) / 60 * s,
                        "config": {k: getattr(config, k) for k in ("num_envs", "update_epochs", "num_minibatches")},
                    }
                )
                print(
                    f"graph={graph} {path} N={n} seeds={s}: {rows[-1]['env_steps_per_s']:,.0f} env-steps/s, "
                    f"{med:.2f} s/update",
                    flush=True,
                )
                # written after every row, so a long benchmark that is stopped keeps what it measured
                write_json(
                    name,
                    {
                        "machine": machine(),
                        "system": args.system,
                        "variant": args.variant,
                        "rows": rows,
                        "complete": False,
                    },
                    args.out,
                )
        ego = {(r["N"], r["seeds"], r["path"]): r for r in rows if r["graph"] == "ego" and r["N"] == n}
        for r in rows:
            if r["graph"] == "scene" and r["N"] == n and (n, r["seeds"], r["path"]) in ego:
                r["speedup_vs_ego"] = r["env_steps_per_s"] / ego[(n, r["seeds"], r["path"])]["env_steps_per_s"]
    info = machine()
    print(f"\nmachine: {info}")
    for r in rows:
        r.setdefault("speedup_vs_ego", float("nan"))
    print_table(
        rows,
        [
            ("graph", "graph"),
            ("path", "path"),
            ("N", "N"),
            ("seeds", "seeds"),
            ("env_steps_per_s", "env-steps/s (all seeds)"),
            ("speedup_vs_ego", "scene / ego"),
            ("s_per_update", "s/update"),
            ("min_2M_steps_per_seed", "min for 2M steps/seed"),
            ("compile_s", "compile s"),
        ],
    )
    print(
        f"wrote {write_json(name, {'machine': info, 'system': args.system, 'variant': args.variant, 'rows': rows, 'complete': True}, args.out)}"  # noqa: E501
    )


if __name__ == "__main__":
    main()
