"""Figures and tables of the paper from the runs and evaluations (cheap: no training, no rollouts).

``python -m experiments.paper.report [--runs-dir runs] [--out experiments/results]`` reads
``<runs-dir>/paper_<variant>_n5_s5/metrics.jsonl`` (training curves, paper Fig. 2) and
``<out>/eval_<variant>.json`` (from ``experiments.paper.evaluate``: Table 1 and the transfer study),
and writes ``fig_training.png`` (each variant's mean ± std over seeds, the original
implementation's curves beside it), ``fig_transfer.png`` and ``tables.md``: Table 1 with the
paper's protocol (training seed 0) and with ours (mean ± std over seeds), the reproduction's bar
for each, goal reach and collisions, and the training summary. The curves it reads are kept compact
in ``<out>/paper_curves.json`` (each run read refreshes its variant there), and Fig. 2 and the
training summary are made from that file: a fresh clone, without the runs, rebuilds the same
figure and tables (``experiments.paper.runs``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from experiments.common import RESULTS, run_label
from experiments.paper.curves import compact_curve, expand_curve, read_curves, write_curves
from experiments.paper.runs import (
    COLORS,
    LABELS,
    PAPER_TABLE1,
    REFERENCE_LABELS,
    REFERENCE_VARIANT,
    VARIANTS,
    paper_run_dir,
)
from mad_gnn.checkpoint import read_metrics
from mad_gnn.cli import prepare

# how the training summary names the file its curves come from (beside tables.md, whatever --out is)
CURVES_LABEL = "paper_curves.json"


def curve(rows: list[dict], key: str = "episode_return"):
    """(env_steps, mean over seeds, std over seeds) of one metric."""
    steps = sorted({r["env_steps"] for r in rows})
    vals = [[r[key] for r in rows if r["env_steps"] == s] for s in steps]
    return np.array(steps), np.array([np.mean(v) for v in vals]), np.array([np.std(v) for v in vals])


def smooth(x: np.ndarray, k: int) -> np.ndarray:
    """Trailing moving average over ``k`` updates (the raw curve is one batch of episodes per point)."""
    if k <= 1 or len(x) < 2:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x, dtype=float)
    for i in range(len(x)):
        lo = max(0, i - k + 1)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def reference_band(variant: str):
    """(env_steps, mean, std, seeds) over the original implementation's seeds, or ``None`` without it."""
    from experiments.paper.reference import reference_curves

    ref = REFERENCE_VARIANT.get(variant)
    if ref is None:
        return None
    try:
        seeds = list(reference_curves(ref).values())
    except FileNotFoundError as e:
        print(f"note: {e}; Fig. 2 is drawn without it")
        return None
    n = min(len(s) for s, _ in seeds)  # the seeds log the same updates (625 x 3,200 steps)
    steps, vals = seeds[0][0][:n], np.stack([r[:n] for _, r in seeds])
    return steps, vals.mean(0), vals.std(0), len(seeds)


def plot_training(runs: dict, path: pathlib.Path, window: int, sources: dict | None = None) -> dict:
    """Paper Fig. 2: each variant's mean ± std over its seeds, and the original implementation's
    curves (mean ± std over its 3 seeds, dashed) where ``../shared/reference`` has them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = {}
    if not any(runs.values()):
        print(f"no training curves (no runs, no paper_curves.json): {path} is left as it is")
        return summary
    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    for v, rows in runs.items():
        if not rows:
            continue
        steps, mean, std = curve(rows)
        m, s = smooth(mean, window), smooth(std, window)
        seeds = sorted({r["seed"] for r in rows})
        ax.plot(steps, m, color=COLORS[v], label=f"{LABELS[v]} ({len(seeds)} seeds)")
        ax.fill_between(steps, m - s, m + s, color=COLORS[v], alpha=0.2)
        band = reference_band(v)
        if band is not None:
            rs, rm, rsd, ref_seeds = band
            rm, rsd = smooth(rm, window), smooth(rsd, window)
            ax.plot(
                rs,
                rm,
                color=COLORS[v],
                ls="--",
                lw=1.2,
                label=f"original implementation, {REFERENCE_LABELS[v]} ({ref_seeds} seeds)",
            )
            ax.fill_between(rs, rm - rsd, rm + rsd, color=COLORS[v], alpha=0.08)
        last = max(r["update"] for r in rows)
        final = [r for r in rows if r["update"] > last - window]  # the last ``window`` updates
        per_seed = [np.mean([r["episode_return"] for r in final if r["seed"] == sd]) for sd in seeds]
        summary[v] = {
            "updates": last,
            "env_steps": int(steps[-1]),
            "seeds": len(seeds),
            "final_return_mean": float(np.mean(per_seed)),
            "final_return_std_seeds": float(np.std(per_seed)),
            "first_return_mean": float(mean[0]),
            "nonfinite_seeds": int(sum(not np.isfinite(x) for x in per_seed)),
            "wall_s": float(max(r["wall_time"] for r in rows)),
            "source": (sources or {}).get(v),
        }
    ax.set_xlabel("env steps")
    ax.set_ylabel("team return per episode (training batch)")
    ax.set_title(f"N=5: mean ± std over seeds ({window}-update moving average)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return summary


def plot_transfer(evals: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for v, ev in evals.items():
        ns = np.array([r["N"] for r in ev["rows"]])
        m = np.array([r["return_per_agent"] for r in ev["rows"]])
        s = np.array([r["return_per_agent_std_seeds"] for r in ev["rows"]])
        ax.errorbar(ns, m, yerr=s, color=COLORS[v], marker="o", capsize=3, label=LABELS[v])
    ax.set_xscale("log")
    ax.set_xlabel("team size N (trained at N=5)")
    ax.set_ylabel("team return per agent per episode")
    ax.set_title("transfer to larger teams (deterministic, disturbance on)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fmt(x, digits=2):
    return "N/A" if x is None else f"{x:.{digits}f}"


def _millions(steps) -> str:
    return f"{steps / 1e6:.2f}M"


def _evaluated(ev: dict) -> str:
    steps = ev.get("env_steps")
    return (f"{ev.get('num_seeds', '?')} seed(s), {_millions(steps)} steps" if steps else "") + (
        ", shipped checkpoint" if ev.get("source") == "shipped" else ""
    )


def the_bar(evals: dict, key) -> list[str]:
    """The reproduction's bar for Table 1, per column: ours at or above the paper's number and above every
    ablation; ``key(row)`` picks the protocol's number. Each line names every ablation's number and
    budget, and calls the verdict provisional while an ablation is missing or was evaluated on
    fewer env steps than ours (a run still under way)."""
    ours_ev = evals.get("mad_gnn") or {}
    ours = {r["N"]: r for r in ours_ev.get("rows", [])}
    full = ours_ev.get("env_steps") or 0
    lines = []
    for n in (5, 7, 10):
        if n not in ours:
            continue
        mine, paper = key(ours[n]), PAPER_TABLE1["mad_gnn"][n]
        parts = [f"the paper's {paper:.1f}: {'below' if paper <= mine else 'above'} ours"]
        beaten, short = [], []
        for v in VARIANTS[1:]:
            ev = evals.get(v) or {}
            row = next((r for r in ev.get("rows", []) if r["N"] == n), None)
            if row is None:
                if PAPER_TABLE1[v].get(n) is not None:  # N/A in the paper too (a fixed-size actor): no entry
                    short.append(f"{LABELS[v]} not evaluated")
                continue
            x, steps = key(row), ev.get("env_steps") or 0
            above = x >= mine
            if above:
                beaten.append(LABELS[v])
            parts.append(
                f"{LABELS[v]} {x:.1f}"
                + (f" at {_millions(steps)} steps" if steps else "")
                + (": at or above ours" if above else ": below ours")
            )
            if steps < full:
                short.append(f"{LABELS[v]} at {_millions(steps)}")
        verdict = "meets" if mine >= paper and not beaten else "falls short of"
        lines.append(
            f"- N={n}: ours {mine:.1f} {verdict} the bar ({'; '.join(parts)})"
            + (f"; provisional: {', '.join(short)} of ours' {_millions(full)} steps" if short else "")
        )
    return lines


TABLE1_HEADER = [
    "| variant | N=5 | N=7 | N=10 | paper N=5 | paper N=7 | paper N=10 | evaluated |",
    "|---|---|---|---|---|---|---|---|",
]


def _table1(evals: dict, cell, untrained: bool) -> list[str]:
    """Table 1's rows, one per variant (``cell(row)`` formats a variant's number at one N), the
    paper's numbers and where ours came from; with ``untrained``, each variant's update-0 row below it."""

    def cells(rows):
        by = {r["N"]: r for r in rows}
        return [cell(by[n]) if n in by else "N/A" for n in (5, 7, 10)]

    lines = []
    for v in VARIANTS:
        ev = evals.get(v)
        paper = [fmt(PAPER_TABLE1[v].get(n), 3) for n in (5, 7, 10)]
        lines.append(
            f"| {LABELS[v]} | "
            + " | ".join(cells(ev["rows"] if ev else []) + paper)
            + f" | {_evaluated(ev) if ev else ''} |"
        )
        if untrained and ev and ev.get("untrained_rows"):
            lines.append(f"| {LABELS[v]}, untrained | " + " | ".join(cells(ev["untrained_rows"]) + [""] * 4) + " |")
    return lines


def tables(evals: dict, training: dict) -> str:
    """Table 1 twice (the paper's protocol: seed 0 of each variant; ours: mean ± std over the
    training seeds), the reproduction's bar, goal reach and collisions, and the training summary."""

    def seed0(r):
        return r["per_seed_return"][0] if r.get("per_seed_return") else r["return_mean"]

    lines = [
        "## Table 1: mean team return per episode (trained at N=5; ours vs the paper)",
        "",
        "Deterministic actions, disturbance on, 100 evaluation episodes per N (the same for every variant).",
        "",
        "The paper's protocol: one trained model per variant (training seed 0).",
        "",
        *TABLE1_HEADER,
    ]
    lines += _table1(evals, lambda r: f"{seed0(r):.2f}", untrained=False)
    lines += [""] + the_bar(evals, seed0)
    lines += [
        "",
        "Ours: the mean over training seeds of each seed's mean return, ± the std across training seeds.",
        "",
        *TABLE1_HEADER,
    ]
    lines += _table1(evals, lambda r: f"{r['return_mean']:.2f} ± {r['return_std_seeds']:.2f}", untrained=True)
    lines += [""] + the_bar(evals, lambda r: r["return_mean"])
    lines += [
        "",
        "## Goal reach and collisions",
        "",
        "| variant | N | episodes | seeds | return | std (seeds) | std (episodes) | return/agent | goal reach | collisions/agent |",  # noqa: E501
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v in VARIANTS:
        for r in (evals.get(v) or {}).get("rows", []):
            lines.append(
                f"| {LABELS[v]} | {r['N']} | {r['episodes']} | {r['seeds']} | {r['return_mean']:.2f} | "
                f"{r['return_std_seeds']:.2f} | {r['return_std_episodes']:.2f} | {r['return_per_agent']:.3f} | "
                f"{r['goal_reach_rate']:.3f} | {r['collisions_per_agent']:.3f} |"
            )
    lines += [
        "",
        "## Training summary",
        "",
        "| variant | seeds | updates | env steps | first-update return | final return (last updates) | std (seeds) | wall time | curves from |",  # noqa: E501
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for v in VARIANTS:
        t = training.get(v)
        if t:
            lines.append(
                f"| {LABELS[v]} | {t['seeds']} | {t['updates']} | {t['env_steps']:,} | {t['first_return_mean']:.2f} | "
                f"{t['final_return_mean']:.2f} | {t['final_return_std_seeds']:.2f} | {t['wall_s'] / 60:.1f} min | "
                f"{t.get('source') or ''} |"
            )
    return "\n".join(lines) + "\n"


def training_rows(runs_dir: pathlib.Path, out: pathlib.Path) -> tuple[dict, dict]:
    """{variant: metric rows} and {variant: where they came from}, read from ``out/paper_curves.json``
    after each paper run's metrics.jsonl is merged into it as a compact curve. A variant is thus
    drawn and summarized from its compact curve whether its run is here or only the file is (a
    fresh clone): the report rebuilt from the shipped inputs is the one its runs gave."""
    fresh, missing = {}, []
    for v in VARIANTS:
        run = paper_run_dir(runs_dir, v)
        rows = read_metrics(run)
        if rows:
            fresh[v] = compact_curve(rows, run_label(run))
        else:
            missing.append((v, run))
    if fresh:
        write_curves(fresh, out / "paper_curves.json")
        print(f"wrote {out / 'paper_curves.json'} (the curves of {', '.join(fresh)})")
    curves = read_curves(out / "paper_curves.json")
    for v, run in missing:
        if v in curves:
            print(f"{v}: no metrics in {run}; Fig. 2 uses the shipped curve of {curves[v]['source']}")
    runs = {v: expand_curve(curves[v]) for v in VARIANTS if v in curves}
    sources = {v: f"{CURVES_LABEL} ({curves[v]['source']})" for v in runs}
    return runs, sources


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--window", type=int, default=5, help="moving-average window (updates) of the curves")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs, sources = training_rows(pathlib.Path(args.runs_dir).expanduser(), out)
    training = plot_training(runs, out / "fig_training.png", args.window, sources)
    evals = {}
    for v in VARIANTS:
        p = out / f"eval_{v}.json"
        if p.exists():
            evals[v] = json.loads(p.read_text())
    if evals:
        plot_transfer(evals, out / "fig_transfer.png")
    text = tables(evals, training)
    (out / "tables.md").write_text(text)
    (out / "training.json").write_text(json.dumps(training, indent=2))
    print(text)
    wrote = ["fig_training.png"] + (["fig_transfer.png"] if evals else []) + ["tables.md", "training.json"]
    print(f"wrote {', '.join(str(out / w) for w in wrote)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
