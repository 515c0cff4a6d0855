"""The paper's runs: the variants, where their runs are, and what a fresh clone falls back to.

``make paper-runs`` trains ``<runs-dir>/paper_<variant>_n5_s5`` (5 seeds x 2M env steps at N=5).
The other paper targets read those runs and, for a variant that has none (a fresh clone, or a
sweep still under way), fall back to what the repository ships:

* the checkpoint of ``experiments/checkpoints/<variant>_n5`` (one seed of such a run: the
  paper's protocol for Table 1 evaluates one trained model per variant) for the evaluations,
  the stability figure and the GIFs;
* the compact per-seed training curves of ``experiments/results/paper_curves.json`` (written by
  ``experiments.paper_report`` whenever it reads a run) for Fig. 2.

Each fallback is said on stdout, so a table is never silently made from the wrong source.
"""
from __future__ import annotations

import json
import pathlib
from typing import Callable

EXPERIMENTS = pathlib.Path(__file__).resolve().parent
SHIPPED = EXPERIMENTS / "checkpoints"
CURVES = EXPERIMENTS / "results" / "paper_curves.json"

VARIANTS = ("mad_gnn", "no_stability", "centralized_actor", "mlp_critic")
LABELS = {"mad_gnn": "ours (MAD-GNN)", "no_stability": "no stability", "centralized_actor": "centralized actor",
          "mlp_critic": "MLP critic"}
COLORS = {"mad_gnn": "tab:blue", "no_stability": "tab:red", "centralized_actor": "tab:green", "mlp_critic": "tab:orange"}
# Table 1 of the paper (mean team return per episode, 100 evaluation seeds, trained at N=5)
PAPER_TABLE1 = {"mad_gnn": {5: 274.086, 7: 371.189, 10: 502.914},
                "no_stability": {5: 203.512, 7: 267.172, 10: 351.562},
                "centralized_actor": {5: 168.535},
                "mlp_critic": {5: 149.961, 7: 191.009, 10: 246.010}}
# the original implementation's curves (../shared/reference) exist for these variants
REFERENCE_VARIANT = {"mad_gnn": "mad_gnn", "no_stability": "no_stability"}
REFERENCE_LABELS = {"mad_gnn": "MAD", "no_stability": "InforMARL"}


def run_name(variant: str) -> str:
    return f"paper_{variant}_n5_s5"


def has_checkpoint(run_dir: pathlib.Path) -> bool:
    ckpts = run_dir / "checkpoints"
    return ckpts.is_dir() and any(p.name.isdigit() for p in ckpts.iterdir())


def resolve(runs_dir, variant: str, log: Callable[[str], None] = print) -> pathlib.Path | None:
    """The run directory to use for ``variant``: the paper run under ``runs_dir`` if it has a
    checkpoint, else the shipped ``experiments/checkpoints/<variant>_n5``, else ``None``."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    run = pathlib.Path(runs_dir).expanduser() / run_name(variant)
    if has_checkpoint(run):
        return run
    shipped = SHIPPED / f"{variant}_n5"
    if has_checkpoint(shipped):
        log(f"{variant}: no checkpoint in {run}; using the shipped {shipped.relative_to(EXPERIMENTS.parent)}")
        return shipped
    log(f"{variant}: no checkpoint in {run} and none shipped; skipped (train it: make paper-runs)")
    return None


# ------------------------------------------------------------------------------------------------
# compact training curves: what Fig. 2 needs of a run's metrics.jsonl, a few kB per variant

CURVE_KEYS = ("episode_return", "goal_reach_rate")


def compact_curve(rows: list[dict], source: str) -> dict:
    """Per update: env steps, the largest wall time, and per seed each of ``CURVE_KEYS`` (rounded
    to 4 significant digits: the curves are drawn and averaged, never resumed from)."""
    seeds = sorted({r["seed"] for r in rows})
    by = {(r["update"], r["seed"]): r for r in rows}
    updates = sorted({r["update"] for r in rows if all((r["update"], s) in by for s in seeds)})
    out = {"source": source, "seeds": len(seeds), "update": updates,
           "env_steps": [by[u, seeds[0]]["env_steps"] for u in updates],
           "wall_time": [round(max(by[u, s]["wall_time"] for s in seeds), 1) for u in updates]}
    for key in CURVE_KEYS:
        out[key] = [[float(f"{by[u, s].get(key, float('nan')):.4g}") for s in seeds] for u in updates]
    return out


def expand_curve(curve: dict) -> list[dict]:
    """The metric rows (one per update and seed) of a compact curve, as ``metrics.jsonl`` has them."""
    rows = []
    for i, u in enumerate(curve["update"]):
        for s in range(curve["seeds"]):
            rows.append({"update": u, "seed": s, "env_steps": curve["env_steps"][i], "wall_time": curve["wall_time"][i],
                         **{k: curve[k][i][s] for k in CURVE_KEYS}})
    return rows


def read_curves(path: pathlib.Path = CURVES) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def write_curves(curves: dict, path: pathlib.Path = CURVES) -> None:
    """Merge ``curves`` ({variant: compact curve}) into the shipped file; other variants stay."""
    merged = {**read_curves(path), **curves}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({v: merged[v] for v in VARIANTS if v in merged}, separators=(",", ":")) + "\n")
