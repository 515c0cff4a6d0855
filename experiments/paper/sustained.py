"""The guarantee under sustained disturbances and model change: each controller judged by what it
does at the first fault, on the same episodes.

``python -m experiments.paper.sustained --system power_grid [--ours RUN] [--no-stability RUN]
[--washout 0.5] [--instance ieee39] [--episodes 100]`` (``make sustained SYSTEM=power_grid``)

Scenarios (parameters of the system, ``--env.*`` flags of every command), per system:

* power grid: nominal; one and two lines tripped in the plant but not in the model, and the same
  with the model reading the breakers' positions (``breaker_telemetry``); the model's
  inertia 0.7 and 1.3 times the plant's; a 0.3 pu load or generation step at a random bus and
  time; a generator trip (its power lost) at a random time; the step and the trip again with
  distributed averaging integral control in the base controller (``base_integral_gain``, 200-step
  episodes, so that it settles at zero frequency);
* navigation (100-step episodes, so that the base controller alone settles): nominal; the model's
  mass 1.2 and 0.5 times the plant's; its damping 3 times; a constant push (wind) on every agent,
  and the same with integral action in the base controller (``base_integral_gain``).

Controllers: ours (the run as trained), ours with the magnitude's internal model of constant
disturbances switched on at ``--washout`` on the same parameters (``policy.washout``), ours trained
with it (``--trained-washout``; the grid's shipped one by default), no-stability, the base controller alone and the
system's references (the grid's monotone controller, fitted on the nominal model). Deterministic
actions, evaluation seed 90417, every controller on the same episodes (``mad_gnn.evaluate``).

Per row: the settled share (final error state below 5% of the initial one), the mean and worst
final/initial error ratio, the settling time (steps after which the error stays below 5%), the
team return, and for the grid the frequency nadir (the largest deviation, Hz).
Writes ``sustained_<system>[_<instance>].{json,md}`` to ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import sys
import time

from experiments.common import RESULTS, machine, run_label
from mad_gnn.cli import prepare

SCENARIOS = {
    "power_grid": {
        "nominal": {},
        "1 line trip": {"env.num_line_trips": 1},
        "2 line trips": {"env.num_line_trips": 2},
        "1 line trip, breakers read": {"env.num_line_trips": 1, "env.breaker_telemetry": True},
        "2 line trips, breakers read": {"env.num_line_trips": 2, "env.breaker_telemetry": True},
        "model inertia x0.7": {"env.nominal_inertia_scale": 0.7},
        "model inertia x1.3": {"env.nominal_inertia_scale": 1.3},
        "0.3 pu power step": {"env.power_step": 0.3},
        "generator trip": {"env.generator_trip": True},
        "0.3 pu power step, DAI base controller": {
            "env.power_step": 0.3,
            "env.base_integral_gain": 0.5,
            "env.episode_length": 200,
        },
        "generator trip, DAI base controller": {
            "env.generator_trip": True,
            "env.base_integral_gain": 0.5,
            "env.episode_length": 200,
        },
    },
    "navigation": {
        "nominal": {"env.episode_length": 100},
        "model mass x1.2": {"env.episode_length": 100, "env.nominal_mass": 1.2},
        "model mass x0.5": {"env.episode_length": 100, "env.nominal_mass": 0.5},
        "model damping x3": {"env.episode_length": 100, "env.nominal_damping": 0.75},
        "wind on every agent": {"env.episode_length": 100, "env.wind_force": 0.5},
        "wind, integral base controller": {
            "env.episode_length": 100,
            "env.wind_force": 0.5,
            "env.base_integral_gain": 0.5,
        },
    },
}
DEFAULT_RUNS = {
    "power_grid": (
        "experiments/checkpoints/power_grid/power_grid_mad_gnn_n10_s3",
        "experiments/checkpoints/power_grid/power_grid_no_stability_n10_s3",
    ),
    "navigation": ("experiments/checkpoints/mad_gnn_n5", "experiments/checkpoints/no_stability_n5"),
}
REFERENCES = {"power_grid": ("monotone",), "navigation": ()}
# a run trained with the internal model, shipped beside the others where there is one
TRAINED_WASHOUT = {
    "power_grid": "experiments/checkpoints/power_grid/power_grid_mad_gnn_washout_n10_s3",
    "navigation": "experiments/checkpoints/navigation/mad_gnn_washout_n5_s1",
}
COLUMNS = [
    ("converged", "settled"),
    ("error_ratio_mean", "mean ratio"),
    ("error_ratio_max", "worst ratio"),
    ("settling_steps", "settling steps"),
    ("return_mean", "return"),
]
EVAL_SEED = 90417


def rows_for(system_name, runs, washout, scenarios, episodes, n, instance, log=print):
    from mad_gnn.evaluate import evaluate, summarize_seeds
    from mad_gnn.run import load_run

    loaded = {label: load_run(path) for label, path in runs.items()}
    rows = []
    for scenario, over in scenarios.items():
        over = dict(over, **({"env.instance": instance} if instance else {}))
        t0 = time.perf_counter()
        cases = []
        for label, (config, state, step) in loaded.items():
            c = config.replace(**over)
            cases.append((label, c, state.params, None, step))
            if label == "ours" and washout and config.policy.washout == 0:
                cases.append(
                    (
                        f"ours + internal model ({washout})",
                        c.replace(**{"policy.washout": washout}),
                        state.params,
                        None,
                        step,
                    )
                )
        base_config = loaded["ours"][0].replace(**over)
        for ref in ("base", *REFERENCES[system_name]):
            cases.append((ref, base_config, None, ref, None))
        for label, c, params, controller, step in cases:
            per_seed = evaluate(c, params, [n], episodes, seed=EVAL_SEED, stacked=True, controller=controller)
            r = summarize_seeds(per_seed, n)
            row = {"scenario": scenario, "controller": label, "update": step, "overrides": over, **r}
            rows.append(row)
            log(
                f"  {scenario:22s} {label:28s} settled {r['converged']:.2f}  ratio {r['error_ratio_mean']:.3f}"
                f" (worst {r['error_ratio_max']:.3f})  return {r['return_mean']:.2f}"
            )
        log(f"  ({time.perf_counter() - t0:.0f} s)")
    return rows


def markdown(result: dict) -> str:
    cols = list(COLUMNS)
    if result["system"] == "power_grid":
        cols.append(("max_freq_dev_hz", "nadir (Hz)"))
    lines = [
        f"Machine: {result['machine']['processor']} ({result['machine']['cpu_count']} cores), "
        f"{result['date']}; {result['episodes']} episodes per row at N = {result['n']}, seed {EVAL_SEED}.",
        "",
        "| scenario | controller | " + " | ".join(h for _, h in cols) + " |",
        "|---|---|" + "|".join("---" for _ in cols) + "|",
    ]
    for r in result["rows"]:
        cells = []
        for k, _ in cols:
            v = r[k]
            cells.append(
                f"{v:.0%}"
                if k == "converged"
                else f"{v:.1f}"
                if k == "settling_steps"
                else f"{v:.3g}"
                if abs(v) < 100
                else f"{v:,.0f}"
            )
        lines.append(f"| {r['scenario']} | {r['controller']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def compact(result: dict) -> str:
    """One row per scenario, one column per controller: ``settled / return``."""
    controllers = list(dict.fromkeys(r["controller"] for r in result["rows"]))
    lines = ["| scenario | " + " | ".join(controllers) + " |", "|---|" + "|".join("---" for _ in controllers) + "|"]
    for scenario in dict.fromkeys(r["scenario"] for r in result["rows"]):
        cells = {r["controller"]: r for r in result["rows"] if r["scenario"] == scenario}
        lines.append(
            f"| {scenario} | "
            + " | ".join(
                f"{cells[c]['converged']:.0%} / {cells[c]['return_mean']:,.1f}" if c in cells else ""
                for c in controllers
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    prepare()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", choices=sorted(SCENARIOS), default="power_grid")
    ap.add_argument("--ours", default=None, help="the mad_gnn run (default: the shipped one)")
    ap.add_argument("--no-stability", dest="no_stability", default=None, help="the no_stability run")
    ap.add_argument(
        "--trained-washout",
        dest="trained_washout",
        default=None,
        help="a mad_gnn run trained with the internal model (default: the shipped one, where there is one)",
    )
    ap.add_argument(
        "--washout",
        type=float,
        default=0.5,
        help="the internal model's rate for the 'ours + internal model' row (0 leaves it out)",
    )
    ap.add_argument("--instance", default=None, help="the grid's instance (default: the run's; ieee39)")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--scenarios", nargs="+", default=None, help="a subset of the system's scenarios, by name")
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args(argv)
    ours, nostab = DEFAULT_RUNS[args.system]
    runs = {"ours": args.ours or ours}
    trained = args.trained_washout or TRAINED_WASHOUT.get(args.system)
    if trained and pathlib.Path(trained).exists():
        runs["ours, trained with the internal model"] = trained
    runs["no stability"] = args.no_stability or nostab
    scenarios = SCENARIOS[args.system]
    if args.scenarios:
        unknown = sorted(set(args.scenarios) - set(scenarios))
        if unknown:
            ap.error(f"--scenarios: {unknown} are not scenarios of {args.system}: {sorted(scenarios)}")
        scenarios = {k: v for k, v in scenarios.items() if k in args.scenarios}
    from mad_gnn.checkpoint import read_config

    n = 10 if args.instance == "ieee39" else read_config(runs["ours"], complete=True).num_agents
    t0 = time.perf_counter()
    rows = rows_for(args.system, runs, args.washout, scenarios, args.episodes, n, args.instance)
    result = {
        "system": args.system,
        "instance": args.instance,
        "n": n,
        "episodes": args.episodes,
        "runs": {k: run_label(v) for k, v in runs.items()},
        "washout": args.washout,
        "rows": rows,
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
        "wall_s": time.perf_counter() - t0,
    }
    stem = f"sustained_{args.system}" + (f"_{args.instance}" if args.instance else "")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps(result, indent=1))
    (out / f"{stem}.md").write_text(markdown(result) + "\nSettled / return:\n\n" + compact(result))
    print(markdown(result))
    print(compact(result))
    print(f"wrote {out / stem}.json and .md ({result['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
