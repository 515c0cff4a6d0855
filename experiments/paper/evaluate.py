"""Evaluate the paper's runs (Table 1 and the transfer study) and write one JSON per run.

``python -m experiments.paper.evaluate [--runs-dir runs | --runs RUN_DIR ...] [--sizes 5 7 10 20 50 100]``

With ``--runs-dir`` (``make paper-eval``) each variant's run is ``<runs-dir>/paper_<variant>_n5_s5``,
or, where that has no checkpoint, the checkpoint shipped in ``experiments/checkpoints/<variant>_n5``
(one seed; ``experiments.paper.runs``), so a fresh clone evaluates what the repository ships.

Every run is trained at N=5. Each team size is evaluated with deterministic actions and the
disturbance on (``mad_gnn.evaluate.evaluate``: all seeds of a run in one vmapped program), on the
same evaluation episodes for every variant (``--seed``). The number of episodes per size (per
training seed) is ``--episodes`` up to N=10, ``--episodes-large`` for 10 < N < 100 and
``--episodes-100`` from N=100 (all 100 by default); the JSON records what was used. Measured on 2
CPU cores (``make bench-eval``, the scene graph): 100 episodes at N=100 take about 30 s per seed,
at N=50 9 s, and each team size compiles its own program in about 10 s. The centralized actor
only runs at its training N (Table 1's N/A). The same variant at its initialisation (the run's
own seeds, update 0) is evaluated at N <= 10 too, as the "before" of each row. Writes
``experiments/results/eval_<variant>.json``, except where that holds the evaluation of all the
seeds of a paper run and this one is of its shipped seed alone (a fresh clone's ``make
paper-eval``): then it goes to ``eval_<variant>_shipped.json``, and Table 1's mean over training
seeds is kept.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax

from experiments.common import RESULTS, machine, run_label
from experiments.paper.runs import SHIPPED, VARIANTS, has_checkpoint, resolve, run_name
from mad_gnn.cli import prepare
from mad_gnn.evaluate import evaluate, summarize_seeds
from mad_gnn.ppo import make_trainer
from mad_gnn.run import load_run


def episodes_for(n: int, args) -> int:
    if n <= 10:
        return args.episodes
    return args.episodes_100 if n >= 100 else args.episodes_large


def evaluate_untrained(config, sizes, args) -> list[dict]:
    """The same variant at its initialisation (the run's own seeds, update 0): Table 1's "before"."""
    trainer = make_trainer(config)
    init = jax.vmap(trainer.init)(jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds))
    per_seed = evaluate(config, init.params, sizes, args.episodes, seed=args.seed, chunk=args.chunk, stacked=True)
    return [summarize_seeds(per_seed, n) for n in sizes]


def evaluate_run(run_dir: str, sizes, args) -> dict:
    config, state, step = load_run(run_dir)
    if config.variant == "centralized_actor":
        sizes = [n for n in sizes if n == config.num_agents]
    rows, timing = [], {}
    # N <= 10 share one padded program; each larger N runs alone (padding 5 agents to 100 wastes compute)
    small = [n for n in sizes if n <= 10]
    for ns in ([small] if small else []) + [[n] for n in sizes if n > 10]:
        episodes = episodes_for(max(ns), args)
        t0 = time.perf_counter()
        per_seed = evaluate(config, state.params, ns, episodes, seed=args.seed, chunk=args.chunk, stacked=True)
        key = ",".join(map(str, ns))
        timing[key] = time.perf_counter() - t0
        rows += [summarize_seeds(per_seed, n) for n in ns]
        print(
            f"  {config.variant}: N={key} x {episodes} episodes x {config.num_seeds} seeds in {timing[key]:.0f} s",
            flush=True,
        )
    rows.sort(key=lambda r: r["N"])
    untrained_rows = evaluate_untrained(config, small, args)
    return {
        "run": run_label(run_dir),
        "source": source(run_dir),
        "variant": config.variant,
        "train_n": config.num_agents,
        "update": step,
        "env_steps": step * config.steps_per_update,
        "num_seeds": config.num_seeds,
        "eval_seed": args.seed,
        "deterministic": True,
        "disturbance": True,
        "wall_s": timing,
        "machine": machine(),
        "rows": rows,
        "untrained_rows": untrained_rows,
    }


def source(run_dir) -> str:
    """``"shipped"`` for a checkpoint in ``experiments/checkpoints/``, else ``"run"``."""
    return "shipped" if pathlib.Path(run_dir).resolve().parent == SHIPPED else "run"


def target(out: pathlib.Path, res: dict) -> pathlib.Path:
    """Where evaluation ``res`` goes: ``eval_<variant>.json``, unless that file evaluates more seeds
    of a run than ``res`` does of a shipped checkpoint; a one-seed evaluation never replaces the
    5-seed one that Table 1's mean over training seeds is read from. A run that is not the
    variant's paper run (a probe, ``--runs ~/runs/p_maginit7_n5_s5``) goes to
    ``eval_<run directory>.json``, so that it never replaces the paper run's evaluation."""
    if res["source"] == "run" and pathlib.Path(res["run"]).name != run_name(res["variant"]):
        return out / f"eval_{pathlib.Path(res['run']).name}.json"
    path = out / f"eval_{res['variant']}.json"
    if res["source"] == "shipped" and path.exists():
        kept = json.loads(path.read_text())
        if kept.get("source") == "run" and kept.get("num_seeds", 1) > res["num_seeds"]:
            print(
                f"{path} evaluates {kept['num_seeds']} seeds of {kept['run']} (update {kept['update']}); kept. "
                f"The shipped checkpoint's evaluation goes beside it"
            )
            return out / f"eval_{res['variant']}_shipped.json"
    return path


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--runs-dir", default="runs", help="where make paper-runs trains (default: runs)")
    which.add_argument("--runs", nargs="+", default=None, help="run directories to evaluate instead")
    ap.add_argument("--sizes", type=int, nargs="+", default=[5, 7, 10, 20, 50, 100])
    ap.add_argument("--episodes", type=int, default=100, help="episodes per N for N <= 10 (Table 1: 100)")
    ap.add_argument("--episodes-large", type=int, default=100, help="episodes per N for 10 < N < 100")
    ap.add_argument("--episodes-100", type=int, default=100, help="episodes per N for N >= 100")
    ap.add_argument("--seed", type=int, default=1234, help="evaluation seed (independent of training seeds)")
    ap.add_argument("--chunk", type=int, default=20, help="episodes per vectorised chunk (memory bound)")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--only-untrained", action="store_true", help="only add the untrained rows to existing JSON")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = args.runs or [r for v in VARIANTS if (r := resolve(args.runs_dir, v)) is not None]
    try:
        return _evaluate_runs(runs, out, args)
    except ValueError as e:  # CheckpointError (a damaged run directory) is a ValueError: one line
        print(f"error: {e}", file=sys.stderr)
        return 2


def _evaluate_runs(runs, out: pathlib.Path, args) -> int:
    for run in runs:
        if not has_checkpoint(pathlib.Path(run)):
            print(f"skip {run}: no checkpoints (train it first: experiments/paper/sweep_cpu.sh)", file=sys.stderr)
            continue
        if args.only_untrained:  # add the untrained rows to an existing evaluation
            config = load_run(run)[0]
            # the file this run's evaluation went to (a probe's is its own, not the paper run's)
            path = target(
                out,
                {
                    "run": run_label(run),
                    "source": source(run),
                    "variant": config.variant,
                    "num_seeds": config.num_seeds,
                },
            )
            res = json.loads(path.read_text())
            small = [r["N"] for r in res["rows"] if r["N"] <= 10]
            res["untrained_rows"] = evaluate_untrained(config, small, args)
            path.write_text(json.dumps(res, indent=2))
            print(f"wrote {path} (untrained rows)")
            continue
        res = evaluate_run(run, args.sizes, args)
        path = target(out, res)
        path.write_text(json.dumps(res, indent=2))
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
