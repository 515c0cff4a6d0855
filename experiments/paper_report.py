"""Figures and tables of the paper from finished runs and evaluations (cheap: no training, no rollouts).

``python -m experiments.paper_report [--out experiments/results]`` reads
``runs/paper_<variant>_n5_s5/metrics.jsonl`` (training curves, paper Fig. 2) and
``experiments/results/eval_<variant>.json`` (from ``experiments.paper_eval``: Table 1 and the
transfer study), and writes ``fig_training.png``, ``fig_transfer.png`` and ``tables.md`` (the
ablation table beside the paper's numbers, the transfer table and the training summary).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from experiments.bench_common import RESULTS

VARIANTS = ("mad_gnn", "no_stability", "centralized_actor", "mlp_critic")
LABELS = {"mad_gnn": "ours (MAD-GNN)", "no_stability": "no stability", "centralized_actor": "centralized actor",
          "mlp_critic": "MLP critic"}
COLORS = {"mad_gnn": "tab:blue", "no_stability": "tab:red", "centralized_actor": "tab:green", "mlp_critic": "tab:orange"}
# Table 1 of the paper (mean team return per episode, 100 evaluation seeds, trained at N=5)
PAPER_TABLE1 = {"mad_gnn": {5: 274.086, 7: 371.189, 10: 502.914},
                "no_stability": {5: 203.512, 7: 267.172, 10: 351.562},
                "centralized_actor": {5: 168.535},
                "mlp_critic": {5: 149.961, 7: 191.009, 10: 246.010}}


def read_metrics(run_dir: pathlib.Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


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


def plot_training(runs: dict, path: pathlib.Path, window: int) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary = {}
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for v, rows in runs.items():
        if not rows:
            continue
        steps, mean, std = curve(rows)
        m, s = smooth(mean, window), smooth(std, window)
        ax.plot(steps, m, color=COLORS[v], label=LABELS[v])
        ax.fill_between(steps, m - s, m + s, color=COLORS[v], alpha=0.2)
        last = rows[-1]["update"]
        final = [r for r in rows if r["update"] > last - window]  # the last ``window`` updates
        seeds = sorted({r["seed"] for r in rows})
        per_seed = [np.mean([r["episode_return"] for r in final if r["seed"] == sd]) for sd in seeds]
        summary[v] = {"updates": last, "env_steps": int(steps[-1]), "seeds": len(seeds),
                      "final_return_mean": float(np.mean([r["episode_return"] for r in final])),
                      "final_return_std_seeds": float(np.std(per_seed)),
                      "first_return_mean": float(mean[0]),
                      "wall_s": float(max(r["wall_time"] for r in rows))}
    ax.set_xlabel("env steps")
    ax.set_ylabel("team return per episode (training batch)")
    ax.set_title(f"N=5: mean ± std over seeds ({window}-update moving average)")
    ax.grid(alpha=0.3)
    ax.legend()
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


def tables(evals: dict, training: dict) -> str:
    lines = ["## Table 1: mean team return per episode (trained at N=5; ours vs the paper)", "",
             "Ours: mean over training seeds of each seed's mean over the evaluation episodes, ± std across "
             "training seeds. Deterministic actions, disturbance on.", "",
             "| variant | N=5 | N=7 | N=10 | paper N=5 | paper N=7 | paper N=10 |", "|---|---|---|---|---|---|---|"]
    for v in VARIANTS:
        ev = evals.get(v)
        by = {r["N"]: r for r in ev["rows"]} if ev else {}
        cells = [f"{by[n]['return_mean']:.2f} ± {by[n]['return_std_seeds']:.2f}" if n in by else "N/A"
                 for n in (5, 7, 10)]
        paper = [fmt(PAPER_TABLE1[v].get(n), 3) for n in (5, 7, 10)]
        lines.append(f"| {LABELS[v]} | " + " | ".join(cells + paper) + " |")
        if ev and ev.get("untrained_rows"):
            ub = {r["N"]: r for r in ev["untrained_rows"]}
            cells = [f"{ub[n]['return_mean']:.2f} ± {ub[n]['return_std_seeds']:.2f}" if n in ub else "N/A"
                     for n in (5, 7, 10)]
            lines.append(f"| {LABELS[v]}, untrained | " + " | ".join(cells + ["", "", ""]) + " |")
    lines += ["", "## Goal reach and collisions", "",
              "| variant | N | episodes | seeds | return | std (seeds) | std (episodes) | return/agent | goal reach | collisions/agent |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for v in VARIANTS:
        for r in (evals.get(v) or {}).get("rows", []):
            lines.append(f"| {LABELS[v]} | {r['N']} | {r['episodes']} | {r['seeds']} | {r['return_mean']:.2f} | "
                         f"{r['return_std_seeds']:.2f} | {r['return_std_episodes']:.2f} | {r['return_per_agent']:.3f} | "
                         f"{r['goal_reach_rate']:.3f} | {r['collisions_per_agent']:.3f} |")
    lines += ["", "## Training summary", "",
              "| variant | seeds | updates | env steps | first-update return | final return (last updates) | std (seeds) | wall time |",
              "|---|---|---|---|---|---|---|---|"]
    for v in VARIANTS:
        t = training.get(v)
        if t:
            lines.append(f"| {LABELS[v]} | {t['seeds']} | {t['updates']} | {t['env_steps']:,} | {t['first_return_mean']:.2f} | "
                         f"{t['final_return_mean']:.2f} | {t['final_return_std_seeds']:.2f} | {t['wall_s'] / 60:.1f} min |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--window", type=int, default=5, help="moving-average window (updates) of the curves")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {v: read_metrics(pathlib.Path(args.runs_dir) / f"paper_{v}_n5_s5") for v in VARIANTS}
    training = plot_training(runs, out / "fig_training.png", args.window)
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
    print(f"wrote {out}/fig_training.png, fig_transfer.png, tables.md, training.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
