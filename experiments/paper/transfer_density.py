"""Transfer to large teams at constant density: the regime a swarm lives in.

``python -m experiments.paper.transfer_density [--n 5 50 250 1000] [--episodes 100]``
(``make transfer-density``)

The shipped navigation policies (ours and no-stability, every training seed, trained at N = 5 in
the 2 x 2 world) are evaluated at each N in ``envs.navigation.constant_density``'s scenario: the
world's side grown with sqrt(N / 5), the obstacles with N / 5, each goal drawn around its agent's
start so that the trip stays the N = 5 task's, the communication radius kept. The graph networks
run on neighbour lists of ``--capacity`` entries found by a cell list (``env.neighbour_capacity``);
links they could not hold are reported (``graph_overflow``). Deterministic actions, evaluation
seed 90417. Per row: the return per agent, the goal-reach rate, collisions per agent, the
overflow (the largest count in an episode's steps, averaged over episodes). Writes
``transfer_density.{json,md}`` to ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import pathlib
import time

from experiments.common import RESULTS, machine, run_label, write_report
from mad_gnn.cli import prepare

RUNS = {"ours": "experiments/checkpoints/mad_gnn_n5", "no stability": "experiments/checkpoints/no_stability_n5"}
EVAL_SEED = 90417


def rows_for(label: str, run: str, sizes, episodes: int, capacity: int, log=print) -> list[dict]:
    from envs.navigation import constant_density
    from mad_gnn.evaluate import evaluate, summarize_seeds
    from mad_gnn.run import load_run

    config, state, step = load_run(run)
    rows = []
    for n in sizes:
        scenario = constant_density(config.env, n)
        over = {f"env.{f}": getattr(scenario, f) for f in ("world_size", "num_obstacles", "goal_spread")}
        over["env.neighbour_capacity"] = capacity
        t0 = time.perf_counter()
        per_seed = evaluate(config.replace(**over), state.params, [n], episodes, seed=EVAL_SEED, stacked=True)
        r = summarize_seeds(per_seed, n)
        r.update(controller=label, run=run_label(run), update=step, world_size=scenario.world_size)
        r["seconds"] = time.perf_counter() - t0  # compile included; performance.md times the paths
        rows.append(r)
        log(
            f"{label:12s} N={n:5d}: return/agent {r['return_per_agent']:8.2f}  goal reach "
            f"{r.get('goal_reach_rate', float('nan')):.3f}  collisions/agent "
            f"{r.get('collisions_per_agent', float('nan')):.3f}  overflow {r.get('graph_overflow', 0):.1f}"
        )
    return rows


def markdown(doc: dict) -> str:
    out = [
        "# Transfer at constant density",
        "",
        f"Machine: {doc['machine']['processor']} ({doc['machine']['cpu_count']} cores), {doc['date']}; "
        f"{doc['episodes']} episodes per row, neighbour lists of {doc['capacity']}.",
        "",
        "| controller | N | world side | return / agent | goal reach | collisions / agent | overflow |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        out.append(
            f"| {r['controller']} | {r['N']} | {2 * r['world_size']:.2f} | {r['return_per_agent']:.2f} | "
            f"{r.get('goal_reach_rate', float('nan')):.3f} | {r.get('collisions_per_agent', float('nan')):.3f} | "
            f"{r.get('graph_overflow', 0):.1f} |"
        )
    return "\n".join(out) + "\n"


def main(argv=None) -> None:
    prepare()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[5, 50, 250, 1000])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--capacity", type=int, default=32)
    ap.add_argument("--out", type=pathlib.Path, default=RESULTS)
    args = ap.parse_args(argv)
    rows = [row for label, run in RUNS.items() for row in rows_for(label, run, args.n, args.episodes, args.capacity)]
    doc = {
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
        "episodes": args.episodes,
        "capacity": args.capacity,
        "rows": rows,
    }
    write_report(args.out, "transfer_density", doc, markdown(doc))


if __name__ == "__main__":
    main()
