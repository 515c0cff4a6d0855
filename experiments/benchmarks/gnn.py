"""FLOP rate of the direction GNN's forward and backward pass, per graph mode.

One jitted ``grad`` of ``sum(GNN(obs)^2)`` over ``--envs`` environments at N=5 (scene: one graph
per environment; ego: one per agent), timed by median; FLOPs from XLA's cost analysis of the
compiled program. Prints a table, writes experiments/results/bench_gnn.json.
"""

from __future__ import annotations

import argparse

import flax.linen as nn
import jax
import jax.numpy as jnp

from envs import navigation as nav
from envs.navigation import EnvParams, reset
from experiments.benchmarks import compile_cold
from experiments.benchmarks.timing import time_median
from experiments.common import machine, print_table, write_json
from mad_gnn.networks import direction_gnn, graph_embeddings
from mad_gnn.policy import PolicyConfig


def bench(graph: str, envs: int, n: int, repeats: int) -> dict:
    cfg = PolicyConfig(graph=graph)
    env = EnvParams(max_agents=n)
    obs, _ = jax.vmap(reset, in_axes=(0, None, None))(jax.random.split(jax.random.PRNGKey(0), envs), env, n)

    class Embed(nn.Module):
        @nn.compact
        def __call__(self, o):
            return graph_embeddings(direction_gnn(cfg, nav.spec(env), "gnn"), graph, o)

    model = Embed()
    params = model.init(jax.random.PRNGKey(1), jax.tree.map(lambda x: x[0], obs))
    loss = lambda p, o: jnp.sum(jax.vmap(lambda x: model.apply(p, x))(o) ** 2)
    compiled = jax.jit(jax.grad(loss)).lower(params, obs).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan")))
    _, med, runs = time_median(compiled, params, obs, repeats=repeats)
    graphs = envs * (n if graph == "ego" else 1)
    return {
        "graph": graph,
        "N": n,
        "envs": envs,
        "graphs": graphs,
        "ms": med * 1e3,
        "gflop": flops / 1e9,
        "gflop_per_s": flops / med / 1e9,
        "ms_per_env": med * 1e3 / envs,
        "runs_s": runs,
    }


def main(argv=None):
    compile_cold()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, default=400)
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rows = [bench(g, args.envs, args.n, args.repeats) for g in ("scene", "ego")]
    print_table(
        rows,
        [
            ("graph", "graph"),
            ("envs", "envs"),
            ("graphs", "graphs"),
            ("ms", "fwd+bwd ms"),
            ("ms_per_env", "ms / env"),
            ("gflop", "GFLOP"),
            ("gflop_per_s", "GFLOP/s"),
        ],
    )
    print(f"wrote {write_json('bench_gnn', {'machine': machine(), 'rows': rows}, args.out)}")


if __name__ == "__main__":
    main()
