"""The paper's runs: the variants, where their runs are, and what a fresh clone falls back to.

``make paper-runs`` trains ``<runs-dir>/paper_<variant>_n5_s5`` (5 seeds x 2M env steps at N=5).
The other paper targets read those runs and, for a variant that has none (a fresh clone, or a
sweep still under way), fall back to what the repository ships:

* the checkpoint of ``experiments/checkpoints/<variant>_n5`` (one seed of such a run: the
  paper's protocol for Table 1 evaluates one trained model per variant) for the evaluations,
  the stability figure and the GIFs;
* the compact per-seed training curves of ``experiments/results/paper_curves.json`` (written by
  ``experiments.paper.report`` whenever it reads a run) for Fig. 2.

Each fallback is said on stdout, so a table is never silently made from the wrong source.

``python -m experiments.paper.runs ship --runs-dir ~/runs`` (``make paper-ship``) replaces each
shipped checkpoint by seed 0 of its finished paper run (``--partial``: of a run still under way).
``python -m experiments.paper.runs status --runs-dir ~/runs`` (``make paper-status``) prints how far
each paper run is, its return beside the reference's, its pace, and whether it is training now.

The sweep runs for days, and a machine may come back without its home directory (a run's
directory is then lost). So a run under way can also be kept somewhere that outlives the machine
(by default ``.runs-in-flight/`` in the checkout, committed): ``python -m experiments.paper.runs
park --runs-dir ~/runs`` (``make paper-park``) copies each paper run's latest complete checkpoint,
its config and its metrics up to it there (``mad_gnn.run.copy_run``, which ``mad-gnn copy-run``
offers for any run; about 4 MB per run), and ``make paper-runs``
first puts back (``unpark``) every parked run that is ahead of the one in its runs directory,
then resumes it. A variant whose finished run is shipped (``experiments/checkpoints/<variant>_n5``
at its budget) counts as done, so a fresh clone does not train it again (``RETRAIN=1`` does).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
from typing import Callable, Sequence

from experiments.paper.curves import VARIANTS  # the paper scripts take it from here
from mad_gnn.cli import prepare

EXPERIMENTS = pathlib.Path(__file__).resolve().parents[1]
SHIPPED = EXPERIMENTS / "checkpoints"
PARKED = EXPERIMENTS.parent / ".runs-in-flight"  # committed with the repository, not packaged

LABELS = {
    "mad_gnn": "ours (MAD-GNN)",
    "no_stability": "no stability",
    "centralized_actor": "centralized actor",
    "mlp_critic": "MLP critic",
}
COLORS = {
    "mad_gnn": "tab:blue",
    "no_stability": "tab:red",
    "centralized_actor": "tab:green",
    "mlp_critic": "tab:orange",
}
# Table 1 of the paper (mean team return per episode, 100 evaluation seeds, trained at N=5)
PAPER_TABLE1 = {
    "mad_gnn": {5: 274.086, 7: 371.189, 10: 502.914},
    "no_stability": {5: 203.512, 7: 267.172, 10: 351.562},
    "centralized_actor": {5: 168.535},
    "mlp_critic": {5: 149.961, 7: 191.009, 10: 246.010},
}
# the original implementation's curves (../shared/reference) exist for these variants
REFERENCE_VARIANT = {"mad_gnn": "mad_gnn", "no_stability": "no_stability"}
REFERENCE_LABELS = {"mad_gnn": "MAD", "no_stability": "InforMARL"}


def run_name(variant: str) -> str:
    return f"paper_{variant}_n5_s5"


def paper_run_dir(runs_dir, variant: str) -> pathlib.Path:
    """``variant``'s paper run directory under ``runs_dir``."""
    return pathlib.Path(runs_dir).expanduser() / run_name(variant)


def shipped_dir(variant: str, shipped=None) -> pathlib.Path:
    """Where seed 0 of ``variant``'s paper run is shipped under ``shipped`` (``SHIPPED``, read at
    call time, if ``None``)."""
    return pathlib.Path(SHIPPED if shipped is None else shipped) / f"{variant}_n5"


def saved_steps(run_dir: pathlib.Path) -> list[int]:
    """The updates of a run's complete checkpoints (orbax names each by its step once it is
    written), read from the directory, without opening orbax."""
    ckpts = run_dir / "checkpoints"
    return sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit()) if ckpts.is_dir() else []


def has_checkpoint(run_dir: pathlib.Path) -> bool:
    return bool(saved_steps(run_dir))


def resolve(runs_dir, variant: str, log: Callable[[str], None] = print) -> pathlib.Path | None:
    """The run directory to use for ``variant``: the paper run under ``runs_dir`` if it has a
    checkpoint, else the shipped ``experiments/checkpoints/<variant>_n5``, else ``None``."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    run = paper_run_dir(runs_dir, variant)
    if has_checkpoint(run):
        return run
    shipped = shipped_dir(variant)
    if has_checkpoint(shipped):
        log(f"{variant}: no checkpoint in {run}; using the shipped {shipped.relative_to(EXPERIMENTS.parent)}")
        return shipped
    log(f"{variant}: no checkpoint in {run} and none shipped; skipped (train it: make paper-runs)")
    return None


# ------------------------------------------------------------------------------------------------
# shipping: seed 0 of each finished paper run becomes experiments/checkpoints/<variant>_n5


def ship(
    runs_dir,
    variants: Sequence[str] = VARIANTS,
    shipped: pathlib.Path = SHIPPED,
    partial: bool = False,
    log: Callable[[str], None] = print,
) -> list[pathlib.Path]:
    """Replace ``shipped/<variant>_n5`` by seed 0 of ``runs_dir/paper_<variant>_n5_s5`` (its latest
    checkpoint, metrics and config, ``mad_gnn.run.extract_seed``), for each variant whose run has
    finished its budget (or has any checkpoint, with ``partial``). The new folder is written beside
    the old one and swapped in only when complete, so a failure leaves the shipped one as it was.
    Returns the folders replaced."""
    from mad_gnn import checkpoint as ckpt
    from mad_gnn.run import extract_seed, swap_in

    done = []
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {v!r}")
        run = paper_run_dir(runs_dir, v)
        if not has_checkpoint(run):
            log(f"{v}: no checkpoint in {run}; nothing shipped")
            continue
        step, budget = ckpt.latest_step(run), ckpt.read_config(run).num_updates
        if step < budget and not partial:
            log(f"{v}: {run} is at update {step} of {budget}; not shipped (--partial ships it as it is)")
            continue
        target = shipped_dir(v, shipped)
        swap_in(target, lambda new: extract_seed(run, 0, new))
        log(f"{v}: shipped seed 0 of {run} at update {step} of {budget} as {target}")
        done.append(target)
    return done


# ------------------------------------------------------------------------------------------------
# status: how far the sweep is


def lock_path(runs_dir, variant: str) -> pathlib.Path:
    """The lock ``experiments/paper/sweep_cpu.sh`` holds while it trains ``variant``'s run."""
    return run_lock(paper_run_dir(runs_dir, variant))


def run_lock(run: pathlib.Path) -> pathlib.Path:
    """The lock file beside run directory ``run``: ``.<run name>.lock`` in its runs directory."""
    return run.parent / f".{run.name}.lock"


def is_held(path: pathlib.Path, locks: pathlib.Path = pathlib.Path("/proc/locks")) -> bool | None:
    """Whether a process holds a ``flock`` on ``path``: read from ``/proc/locks`` (Linux), without
    taking the lock, which a sweep starting at that moment would then see as held and skip.
    ``None`` where that cannot be told (another OS)."""
    if not path.exists():
        return False
    try:
        st, table = path.stat(), locks.read_text()
    except OSError:
        return None
    want = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    return any(len(f) >= 6 and f[1] == "FLOCK" and f[5] == want for f in (line.split() for line in table.splitlines()))


def _reached(run: pathlib.Path, total_env_steps: int) -> bool:
    """Whether ``run`` has a complete checkpoint at the last update that ``total_env_steps`` holds
    (``TrainConfig.num_updates``: a budget that is not a multiple of an update ends one short of it).
    Reads config.json as JSON, so the sweep's bookkeeping does not import JAX."""
    saved = saved_steps(run)
    if not saved:
        return False
    config = json.loads((run / "config.json").read_text())
    steps_per_update = config["num_envs"] * config["env"]["episode_length"]  # TrainConfig.steps_per_update
    return saved[-1] >= total_env_steps // steps_per_update


def unfinished(
    runs_dir,
    variants: Sequence[str],
    total_env_steps: int,
    shipped: pathlib.Path | None = SHIPPED,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> list[str]:
    """The variants, in order, whose paper run has no checkpoint at ``total_env_steps`` yet (the
    sweep's budget, which a resume applies over the saved one). ``experiments/paper/sweep_cpu.sh`` trains
    these alone: a finished run is not started again (its resume would compile for nothing), and
    no more lanes start than there are runs left. A variant with no run in ``runs_dir`` whose
    shipped checkpoint (``shipped/<variant>_n5``) is at the budget is finished too: its run was
    trained and shipped before (``shipped=None`` trains it again)."""
    left = []
    for v in variants:
        run = paper_run_dir(runs_dir, v)
        if _reached(run, total_env_steps):
            continue
        ship = None if shipped is None else shipped_dir(v, shipped)
        if not saved_steps(run) and ship is not None and _reached(ship, total_env_steps):
            log(f"{v}: finished and shipped as {ship}; not trained again (RETRAIN=1 trains it)")
            continue
        left.append(v)
    return left


# ------------------------------------------------------------------------------------------------
# parking: the paper's runs under way copied where they outlive the machine, and put back


def _named(variants: Sequence[str], runs: Sequence[str]) -> list[tuple[str, str]]:
    """(label, run directory name) for each paper variant, then for each other run (a probe) by name."""
    for r in runs:
        if not r or "/" in r or r.startswith("."):
            raise ValueError(f"--runs: {r!r} is not a run directory's name in --runs-dir")
    return [(v, run_name(v)) for v in variants] + [(r, r) for r in runs]


def _settled(run: pathlib.Path, variant: str, step: int, shipped: pathlib.Path, results: pathlib.Path) -> bool:
    """Whether a paper run needs no parking: it is at its budget (``step``), its seed 0 is shipped at
    that update, and ``results/eval_<variant>.json`` evaluates that run's update with all its seeds.
    Such a run is kept by the repository already; parking it again would only add 4 MB to the history."""
    config = json.loads((run / "config.json").read_text())
    ev = results / f"eval_{variant}.json"
    if (
        not _reached(run, config["total_env_steps"])
        or saved_steps(shipped_dir(variant, shipped))[-1:] != [step]
        or not ev.exists()
    ):
        return False
    ev = json.loads(ev.read_text())
    return ev.get("source") == "run" and ev.get("update") == step and ev.get("num_seeds") == config["num_seeds"]


def park(
    runs_dir,
    variants: Sequence[str] = VARIANTS,
    parked: pathlib.Path = PARKED,
    log: Callable[[str], None] = print,
    runs: Sequence[str] = (),
    shipped: pathlib.Path = SHIPPED,
    results: pathlib.Path = EXPERIMENTS / "results",
) -> list[pathlib.Path]:
    """Copy each paper run of ``runs_dir`` (and each other run named in ``runs``) that is ahead of
    its parked copy into ``parked/<run>``: its latest complete checkpoint, config and metrics. Safe
    while the run trains: orbax renames a checkpoint into place only once complete, and the next
    one is minutes away. A paper run that is finished, shipped and evaluated (``_settled``) is not
    parked. Returns the folders written."""
    from mad_gnn.run import copy_run

    done = []
    for v, name in _named(variants, runs):
        run, out = pathlib.Path(runs_dir).expanduser() / name, pathlib.Path(parked) / name
        saved, have = saved_steps(run), saved_steps(out)
        if not saved:
            continue
        if v in VARIANTS and _settled(run, v, saved[-1], pathlib.Path(shipped), pathlib.Path(results)):
            log(f"{v}: finished, shipped and evaluated at update {saved[-1]}; not parked")
            continue
        if have and have[-1] >= saved[-1]:
            log(f"{v}: parked at update {have[-1]} already (the run is at {saved[-1]})")
            continue
        copy_run(run, out, saved[-1])
        log(f"{v}: parked {run} at update {saved[-1]} as {out}")
        done.append(out)
    return done


def unpark(
    runs_dir,
    variants: Sequence[str] = VARIANTS,
    parked: pathlib.Path = PARKED,
    log: Callable[[str], None] = print,
    runs: Sequence[str] = (),
) -> list[pathlib.Path]:
    """Put back into ``runs_dir`` each parked run that is ahead of the one there (or where there is
    none), so that the sweep resumes it. A run that a process holds (it trains) is left alone, and
    so is one at or past its parked update: nothing newer is ever overwritten. Returns the run
    directories written. ``runs``: other runs (probes) to put back, by name."""
    from mad_gnn.run import copy_run

    done = []
    for v, name in _named(variants, runs):
        src, run = pathlib.Path(parked) / name, pathlib.Path(runs_dir).expanduser() / name
        have, there = saved_steps(src), saved_steps(run)
        if not have or (there and there[-1] >= have[-1]):
            continue
        if is_held(run_lock(run)):
            log(f"{v}: {run} is being trained; the parked copy (update {have[-1]}) is not put back")
            continue
        run.parent.mkdir(parents=True, exist_ok=True)
        copy_run(src, run, have[-1])
        log(
            f"{v}: put back the parked run at update {have[-1]} as {run}"
            + (f" (it was at update {there[-1]})" if there else "")
        )
        done.append(run)
    return done


def status(
    runs_dir,
    variants: Sequence[str] = VARIANTS,
    window: int = 10,
    parked: pathlib.Path = PARKED,
    shipped: pathlib.Path = SHIPPED,
) -> list[dict]:
    """One dict per variant: updates done of the budget, the latest checkpoint, the mean (and range)
    over seeds of the last update's return, the reference's mean at the same env steps (where the
    original implementation logged that variant), non-finite seed-updates, seconds per update (the
    median over the last ``window`` checkpoint segments, so one paused segment does not count),
    whether it trains now, the hours left at that pace, and the updates of its parked copy in
    ``parked`` and of its shipped checkpoint in ``shipped`` (``None``: none), which are what
    survive the machine."""
    import numpy as np

    from experiments.paper.reference import at, reference_curves
    from mad_gnn import checkpoint as ckpt

    out = []
    for v in variants:
        run = paper_run_dir(runs_dir, v)
        kept = saved_steps(paper_run_dir(parked, v))
        ship = saved_steps(shipped_dir(v, shipped))
        row = {
            "variant": v,
            "run": str(run),
            "training": is_held(lock_path(runs_dir, v)),
            "parked": kept[-1] if kept else None,
            "shipped": ship[-1] if ship else None,
        }
        rows = ckpt.read_metrics(run) if (run / "metrics.jsonl").exists() else []
        if not rows:
            out.append({**row, "update": 0})
            continue
        budget = ckpt.read_config(run).num_updates
        last = max(r["update"] for r in rows)
        final = [r for r in rows if r["update"] == last]
        returns = [r["episode_return"] for r in final]
        ends = sorted({r["wall_time"]: r["update"] for r in rows}.items())  # one wall time per segment
        rates = [(w1 - w0) / (u1 - u0) for (w0, u0), (w1, u1) in zip(ends, ends[1:]) if u1 > u0][-window:]
        pace = float(np.median(rates)) if rates else None
        steps = final[0]["env_steps"]
        ref = None
        if v in REFERENCE_VARIANT:
            try:
                ref = float(np.mean([at(s, r, steps) for s, r in reference_curves(REFERENCE_VARIANT[v]).values()]))
            except FileNotFoundError:
                pass
        out.append(
            {
                **row,
                "update": last,
                "budget": budget,
                "checkpoint": ckpt.latest_step(run),
                "env_steps": steps,
                "return_mean": float(np.mean(returns)),
                "return_min": min(returns),
                "return_max": max(returns),
                "reference": ref,
                "nonfinite": sum(bool(r.get("nonfinite")) for r in rows),
                "s_per_update": pace,
                "hours_left": None if pace is None else (budget - last) * pace / 3600,
            }
        )
    return out


def format_status(rows: list[dict]) -> str:
    lines = [
        "| variant | update | env steps | return, mean over seeds (range) | reference | s / update | "
        "training now | hours left at this pace | parked (in the repository) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        now = {True: "yes", False: "no", None: "?"}[r["training"]]
        kept = "no" if r.get("parked") is None else f"update {r['parked']}"
        if not r["update"]:
            where = "no run here" + ("" if r.get("shipped") is None else f"; shipped at update {r['shipped']}")
            lines.append(f"| {r['variant']} | {where} | | | | | {now} | | {kept} |")
            continue
        ref = "" if r["reference"] is None else f"{r['reference']:+.0f}"
        pace = "" if r["s_per_update"] is None else f"{r['s_per_update']:.0f}"
        left = "done" if r["update"] >= r["budget"] else ("" if r["hours_left"] is None else f"{r['hours_left']:.1f}")
        bad = f", {r['nonfinite']} non-finite seed-updates" if r["nonfinite"] else ""
        saved = "no checkpoint" if r["checkpoint"] is None else f"checkpoint {r['checkpoint']}"
        lines.append(
            f"| {r['variant']} | {r['update']} / {r['budget']} ({saved}) | "
            f"{r['env_steps'] / 1e6:.2f}M | {r['return_mean']:+.1f} ({r['return_min']:+.0f} to "
            f"{r['return_max']:+.0f}){bad} | {ref} | {pace} | {now} | {left} | {kept} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    sp = sub.add_parser("ship", help="seed 0 of each finished paper run becomes its shipped checkpoint")
    sp.add_argument("--runs-dir", default="runs")
    sp.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    sp.add_argument("--partial", action="store_true", help="also ship runs that have not finished their budget")
    st = sub.add_parser("status", help="how far each paper run is, and whether it trains now")
    st.add_argument("--runs-dir", default="runs")
    st.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    st.add_argument("--parked", default=str(PARKED))
    td = sub.add_parser(
        "todo", help="the variants whose paper run has not reached --total-env-steps (for sweep_cpu.sh)"
    )
    td.add_argument("--runs-dir", default="runs")
    td.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    td.add_argument("--total-env-steps", type=int, required=True)
    td.add_argument("--shipped", default=str(SHIPPED), help="where finished runs are shipped ('' : train them again)")
    for name, fn in (
        ("park", "copy each paper run's latest checkpoint into --parked (commit it)"),
        ("unpark", "put back each parked run that is ahead of the one in --runs-dir"),
    ):
        pk = sub.add_parser(name, help=fn)
        pk.add_argument("--runs-dir", default="runs")
        pk.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
        pk.add_argument("--parked", default=str(PARKED))
        pk.add_argument(
            "--runs",
            nargs="+",
            default=[],
            metavar="NAME",
            help="other runs in --runs-dir (probes), by directory name, as well as the paper's",
        )
    args = ap.parse_args(argv)
    try:
        if args.command == "ship":
            ship(args.runs_dir, args.variants, partial=args.partial)
        elif args.command == "todo":
            print(" ".join(unfinished(args.runs_dir, args.variants, args.total_env_steps, args.shipped or None)))
        elif args.command in ("park", "unpark"):
            (park if args.command == "park" else unpark)(
                args.runs_dir, args.variants, pathlib.Path(args.parked), runs=args.runs
            )
        else:
            print(format_status(status(args.runs_dir, args.variants, parked=pathlib.Path(args.parked))))
    except ValueError as e:  # a bad argument, or a damaged run directory (CheckpointError): one line
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
