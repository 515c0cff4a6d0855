"""`make bench-env`: jitted, vmapped environment steps per second with random actions.

Each timed call runs ``--steps`` steps of ``batch`` environments in one ``lax.scan`` and folds
every observation field into a checksum, so observation and graph construction are always
computed (XLA cannot drop them as dead code). Reported: median over repeats. ``--system``
picks the network system (``envs.registry``; navigation with 3 obstacles by default); its results
go to ``bench_env.json`` (navigation) or ``bench_env_<system>.json``.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from envs import registry
from experiments.benchmarks import compile_cold
from experiments.benchmarks.timing import time_median
from experiments.common import machine, print_table, write_json


def make_rollout(system, params, batch: int, steps: int):
    m = system.spec(params).action_dim

    def one_env_step(key, state, action):
        obs, state, r, done, info = system.step(key, state, action, params)
        checksum = sum(x.sum() for x in jax.tree.leaves((obs, r, info)))
        return state, checksum

    @jax.jit
    def rollout(key, n):
        _, states = jax.vmap(lambda k: system.reset(k, params, n))(jax.random.split(key, batch))

        def body(carry, k):
            states, acc = carry
            ka, kw = jax.random.split(k)
            actions = jax.random.uniform(ka, (batch, params.max_agents, m), minval=-1.0, maxval=1.0)
            states, cs = jax.vmap(one_env_step)(jax.random.split(kw, batch), states, actions)
            return (states, acc + cs.sum()), None

        (states, acc), _ = jax.lax.scan(body, (states, jnp.zeros(())), jax.random.split(key, steps))
        return acc

    return rollout


def main(argv=None):
    compile_cold()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[5, 10, 20, 50])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 1024, 4096])
    ap.add_argument("--steps", type=int, default=25, help="steps per timed call (one episode)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--system", default="navigation", choices=registry.names())
    ap.add_argument("--out", default=None, help="JSON path (default experiments/results/bench_env[_<system>].json)")
    args = ap.parse_args(argv)

    system = registry.get(args.system)
    rows = []
    for n in args.n:
        extra = {"num_obstacles": 3} if args.system == "navigation" else {}
        params = system.default_params(max_agents=n, **extra)
        for b in args.batch:
            fn = make_rollout(system, params, b, args.steps)
            compile_s, med, runs = time_median(fn, jax.random.PRNGKey(0), n, repeats=args.repeats)
            rows.append(
                {
                    "N": n,
                    "batch": b,
                    "steps_per_s": b * args.steps / med,
                    "agent_steps_per_s": b * args.steps * n / med,
                    "median_s": med,
                    "compile_s": compile_s,
                    "runs_s": runs,
                }
            )
            print(f"N={n:3d} batch={b:5d}: {rows[-1]['steps_per_s']:>12,.0f} env-steps/s", flush=True)
    info = machine()
    print(f"\nmachine: {info}")
    print_table(
        rows,
        [
            ("N", "N"),
            ("batch", "batch"),
            ("steps_per_s", "env-steps/s"),
            ("agent_steps_per_s", "agent-steps/s"),
            ("compile_s", "compile s"),
        ],
    )
    name = "bench_env" if args.system == "navigation" else f"bench_env_{args.system}"
    path = write_json(
        name, {"machine": info, "system": args.system, "steps_per_call": args.steps, "rows": rows}, args.out
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
