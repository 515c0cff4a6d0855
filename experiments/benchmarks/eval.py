"""`make bench-eval`: wall time to evaluate deterministic episodes at large team sizes.

For each graph mode and N, ``--episodes`` deterministic 25-step episodes of the MAD-GNN actor
(the disturbance on, as Table 1) run as one jitted program (``lax.map`` over chunks of
episodes, each chunk vmapped, as many as ``mad_gnn.evaluate.episodes_per_batch`` gives),
compiled ahead of time so compile and run times are apart; the
run time is the median of ``--repeats`` calls; one episode's working memory is XLA's plan for a
single-episode program (``memory_analysis().temp_size_in_bytes``). The parameters are an initialisation: the cost
does not depend on their values. The ego mode's per-agent graphs cost O(N E^2) memory per
step, so it is skipped above ``--ego-max-n``. The JSON is rewritten after every row. Prints a table, writes
experiments/results/bench_eval.json.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from experiments.benchmarks import compile_cold
from experiments.benchmarks.timing import time_median
from experiments.common import machine, print_table, write_json
from mad_gnn.config import TrainConfig
from mad_gnn.evaluate import episodes_per_batch, make_rollout
from mad_gnn.policy import make_policy


def bench(config: TrainConfig, n: int, episodes: int, repeats: int):
    params = make_policy(config.policy, config.network_system.spec(config.env.replace(max_agents=n))).init(
        jax.random.PRNGKey(0)
    )
    rollout = make_rollout(config, n)
    chunk = min(episodes, episodes_per_batch(config, n))  # the library's choice (mad_gnn.evaluate)
    keys = jax.random.split(jax.random.PRNGKey(1), episodes)

    @jax.jit
    def run(params, keys):
        out = jax.lax.map(lambda k: rollout(params, k, n), keys, batch_size=chunk)
        return out["team_return"]

    t0 = time.perf_counter()
    compiled = run.lower(params, keys).compile()
    compile_s = time.perf_counter() - t0
    # one episode's working memory, as XLA's buffer assignment plans it (temporaries, not the inputs)
    one = jax.jit(lambda p, k: rollout(p, k, n)["team_return"]).lower(params, keys[0]).compile()
    episode_mib = one.memory_analysis().temp_size_in_bytes / 2**20
    _, med, runs = time_median(compiled, params, keys, repeats=repeats)
    returns = jax.device_get(compiled(params, keys))
    return {
        "system": config.network_system.name,
        "graph": config.policy.graph,
        "path": f"lists, K = {config.env.neighbour_capacity}"
        if getattr(config.env, "neighbour_capacity", 0)
        else "dense",
        "N": n,
        "episodes": episodes,
        "chunk": chunk,
        "run_s": med,
        "ms_per_episode": med / episodes * 1e3,
        "compile_s": compile_s,
        "episode_temp_mib": episode_mib,
        "runs_s": runs,
        "finite": bool(jnp.isfinite(returns).all()),
    }


def main(argv=None):
    compile_cold()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[5, 20, 50, 100, 200])
    ap.add_argument("--graph", nargs="+", default=["scene", "ego"], choices=["scene", "ego"])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--ego-max-n",
        type=int,
        default=20,
        help="largest N run in the ego mode (at N=50 one call takes about 7 minutes here)",
    )
    ap.add_argument("--system", default="navigation", help="the system (a name, module:CLASS or file.py:CLASS)")
    ap.add_argument(
        "--capacity",
        type=int,
        nargs="+",
        default=[0],
        help="graph paths: 0 the dense one, K > 0 neighbour lists of K entries (the system's "
        "env.neighbour_capacity); each N runs every path",
    )
    ap.add_argument(
        "--dense-max-n",
        type=int,
        default=None,
        help="largest N run on the dense path (capacity 0); above it only the lists run",
    )
    ap.add_argument(
        "--constant-density",
        action="store_true",
        help="navigation's world grown with sqrt(N) and its obstacles with N (envs.navigation.constant_density)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    stem = "bench_eval" if args.system == "navigation" else f"bench_eval_{args.system}"
    if args.constant_density:
        stem += "_constant_density"
    rows = []
    for graph in args.graph:
        for n in args.n:
            if graph == "ego" and n > args.ego_max_n:
                print(f"graph=ego N={n}: skipped (> --ego-max-n {args.ego_max_n})", flush=True)
                continue
            for capacity in args.capacity:
                if not capacity and args.dense_max_n is not None and n > args.dense_max_n:
                    print(f"graph={graph} dense N={n}: skipped (> --dense-max-n {args.dense_max_n})", flush=True)
                    continue
                over = {"system": args.system, "policy.graph": graph, "num_agents": n, "env.max_agents": n}
                if capacity:
                    over["env.neighbour_capacity"] = capacity
                if args.constant_density:
                    from envs.navigation import EnvParams, constant_density

                    dense = constant_density(EnvParams(), n)
                    over.update({f"env.{f}": getattr(dense, f) for f in ("world_size", "num_obstacles", "goal_spread")})
                config = TrainConfig().replace(**over)
                rows.append(bench(config, n, args.episodes, args.repeats))
                r = rows[-1]
                print(
                    f"graph={graph} {r['path']} N={n}: {r['run_s']:.2f} s for {args.episodes} episodes "
                    f"(compile {r['compile_s']:.1f} s)",
                    flush=True,
                )
                write_json(stem, {"machine": machine(), "rows": rows, "complete": False}, args.out)
    info = machine()
    print(f"\nmachine: {info}")
    print_table(
        rows,
        [
            ("graph", "graph"),
            ("path", "path"),
            ("N", "N"),
            ("episodes", "episodes"),
            ("run_s", "s (median)"),
            ("ms_per_episode", "ms / episode"),
            ("compile_s", "compile s"),
            ("episode_temp_mib", "MiB / episode"),
        ],
    )
    print(f"wrote {write_json(stem, {'machine': info, 'rows': rows, 'complete': True}, args.out)}")


if __name__ == "__main__":
    main()
