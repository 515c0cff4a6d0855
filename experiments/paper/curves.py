"""Compact training curves: what Fig. 2 needs of a run's ``metrics.jsonl``, a few kB per variant,
kept in ``experiments/results/paper_curves.json`` so a clone without the runs can draw them."""

from __future__ import annotations

import json
import pathlib

# the paper's four variants, in the order of its tables
VARIANTS = ("mad_gnn", "no_stability", "centralized_actor", "mlp_critic")

CURVE_KEYS = ("episode_return", "goal_reach_rate")


def compact_curve(rows: list[dict], source: str) -> dict:
    """Per update: env steps, the largest wall time, and per seed each of ``CURVE_KEYS`` (rounded
    to 4 significant digits: the curves are drawn and averaged, never resumed from)."""
    seeds = sorted({r["seed"] for r in rows})
    by = {(r["update"], r["seed"]): r for r in rows}
    updates = sorted({r["update"] for r in rows if all((r["update"], s) in by for s in seeds)})
    out = {
        "source": source,
        "seeds": len(seeds),
        "update": updates,
        "env_steps": [by[u, seeds[0]]["env_steps"] for u in updates],
        "wall_time": [round(max(by[u, s]["wall_time"] for s in seeds), 1) for u in updates],
    }
    for key in CURVE_KEYS:
        out[key] = [[float(f"{by[u, s].get(key, float('nan')):.4g}") for s in seeds] for u in updates]
    return out


def expand_curve(curve: dict) -> list[dict]:
    """The metric rows (one per update and seed) of a compact curve, as ``metrics.jsonl`` has them."""
    rows = []
    for i, u in enumerate(curve["update"]):
        for s in range(curve["seeds"]):
            rows.append(
                {
                    "update": u,
                    "seed": s,
                    "env_steps": curve["env_steps"][i],
                    "wall_time": curve["wall_time"][i],
                    **{k: curve[k][i][s] for k in CURVE_KEYS},
                }
            )
    return rows


def read_curves(path: pathlib.Path) -> dict:
    return json.loads(path.read_text()) if path.exists() else {}


def write_curves(curves: dict, path: pathlib.Path) -> None:
    """Merge ``curves`` ({variant: compact curve}) into the file at ``path``; other variants stay."""
    merged = {**read_curves(path), **curves}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({v: merged[v] for v in VARIANTS if v in merged}, separators=(",", ":")) + "\n")
