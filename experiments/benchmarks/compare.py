"""`make bench-compare BASE=<commit>`: this tree's speed against another commit's, in one run.

The machine's speed moves between hours (by up to 1.7x here), so a speed ratio means something only
when both sides are measured on the same machine at the same time. For every case, ``--rounds``
rounds run the base commit's benchmark and this tree's alternately, each in a fresh process (base,
new, base, new, ...), so that a slow spell of the machine falls on both; the reported ratio is of the
medians over rounds, and every adjacent pair's ratio is kept beside it. Run it with nothing else
running: a second process on two cores halves whichever side it overlaps.

The base commit is checked out as a detached git worktree under the system's temporary folder and
run with this tree's Python environment; each side runs its own benchmark script (``make
bench-train``'s and ``make bench-eval``'s, wherever that commit keeps them) with the same arguments,
so each measures its own defaults; ``--variant LABEL='FLAGS'`` adds this tree's benchmark with extra
flags (``--update-epochs 2`` ...) as a further side of the train cases, interleaved with the others.
Cases:

* ``train:N:S``: one PPO update (rollout and update) of the default config at N agents, S vmapped
  seeds (scene graphs): env steps per second over all seeds, and the compile time;
* ``eval:N``: 100 deterministic evaluation episodes at N agents: seconds.

Prints a table, writes experiments/results/compare_<base commit, 7 digits>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

from experiments.common import labelled_flags, machine, print_table, write_json
from mad_gnn.xla import SAFE_CPU_SCHEDULER

ROOT = pathlib.Path(__file__).resolve().parents[2]
DEFAULT_CASES = ("train:5:1", "train:10:1", "train:5:5", "eval:100")
# where a commit keeps make bench-train's and make bench-eval's scripts, newest layout first
SCRIPTS = {
    "train": ("experiments/benchmarks/train.py", "experiments/bench_train.py"),
    "eval": ("experiments/benchmarks/eval.py", "experiments/bench_eval.py"),
}


def parse_case(text: str) -> dict:
    parts = text.split(":")
    try:
        if parts[0] == "train" and len(parts) == 3:
            return {"case": text, "kind": "train", "N": int(parts[1]), "seeds": int(parts[2])}
        if parts[0] == "eval" and len(parts) == 2:
            return {"case": text, "kind": "eval", "N": int(parts[1])}
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"case {text!r}: expected train:N:SEEDS or eval:N")


def module_of(tree: pathlib.Path, kind: str) -> str:
    for rel in SCRIPTS[kind]:
        if (tree / rel).exists():
            return rel[:-3].replace("/", ".")
    raise SystemExit(f"{tree}: no benchmark script for {kind!r} (looked for {', '.join(SCRIPTS[kind])})")


def run_case(tree: pathlib.Path, case: dict, repeats: int, out: pathlib.Path, flags=()) -> dict:
    """One fresh process of ``tree``'s benchmark for ``case`` (with ``flags``); its row of the JSON it writes."""
    args = ["--n", str(case["N"]), "--graph", "scene", "--repeats", str(repeats), "--out", str(out)]
    if case["kind"] == "train":
        args += ["--seeds", str(case["seeds"]), *flags]
    # every side compiles cold: no persistent compilation cache, whatever the commit would turn on
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(
        PYTHONPATH=str(tree),
        MAD_GNN_CACHE="0",
        JAX_ENABLE_COMPILATION_CACHE="false",
        XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + SAFE_CPU_SCHEDULER).strip(),
    )
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-m", module_of(tree, case["kind"]), *args], cwd=tree, env=env, capture_output=True, text=True
    )
    if res.returncode != 0:
        raise SystemExit(f"{tree} {case['case']} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    row = json.loads(out.read_text())["rows"][0]
    speed = row["env_steps_per_s"] if case["kind"] == "train" else 1.0 / row["run_s"]
    return {
        "speed": speed,
        "compile_s": row["compile_s"],
        "runs_s": row["runs_s"],
        "process_s": time.perf_counter() - t0,
    }


def checkout(base: str, where: pathlib.Path) -> str:
    sha = subprocess.run(
        ["git", "rev-parse", "--verify", f"{base}^{{commit}}"], cwd=ROOT, capture_output=True, text=True
    )
    if sha.returncode != 0:
        raise SystemExit(f"--base {base!r}: not a commit of this repository ({sha.stderr.strip()})")
    subprocess.run(
        ["git", "worktree", "add", "--detach", "--force", str(where), sha.stdout.strip()],
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    return sha.stdout.strip()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True, help="the commit to compare against (a hash, tag or branch)")
    ap.add_argument(
        "--cases",
        nargs="+",
        type=parse_case,
        default=[parse_case(c) for c in DEFAULT_CASES],
        help=f"train:N:SEEDS or eval:N (default: {' '.join(DEFAULT_CASES)})",
    )
    ap.add_argument("--rounds", type=int, default=3, help="base/new pairs of processes per case")
    ap.add_argument("--repeats", type=int, default=2, help="timed calls per process (after a warm one)")
    ap.add_argument(
        "--variant",
        action="append",
        default=[],
        type=lambda t: labelled_flags(t, "--variant", reserved=("base", "new")),
        help="LABEL='FLAGS': this tree's train benchmark with these flags, as a further side",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.repeats < 1:
        ap.error("--rounds and --repeats must be at least 1")
    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    dirty = bool(
        subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
    )
    with tempfile.TemporaryDirectory(prefix="mad_gnn_compare_") as tmp:
        tmp = pathlib.Path(tmp)
        base_tree = tmp / "base"
        sha = checkout(args.base, base_tree)
        try:
            result = {
                "base": args.base,
                "base_commit": sha,
                "new": head + (" (with uncommitted changes)" if dirty else ""),
                "rounds": args.rounds,
                "repeats": args.repeats,
                "cases": [],
            }
            result["machine"] = machine()
            for case in args.cases:
                order = [("base", base_tree, []), ("new", ROOT, [])]
                if case["kind"] == "train":
                    order += [(label, ROOT, flags) for label, flags in args.variant]
                sides = {side: [] for side, _, _ in order}
                for r in range(args.rounds):
                    for side, tree, flags in order:
                        sides[side].append(run_case(tree, case, args.repeats, tmp / f"{side}.json", flags))
                        print(
                            f"{case['case']} round {r + 1} {side}: speed {sides[side][-1]['speed']:.4g}, "
                            f"compile {sides[side][-1]['compile_s']:.1f} s",
                            flush=True,
                        )
                med = {
                    s: {k: float(np.median([x[k] for x in v])) for k in ("speed", "compile_s")}
                    for s, v in sides.items()
                }
                row = {
                    **case,
                    "unit": "env-steps/s" if case["kind"] == "train" else "1/s (100 episodes)",
                    "base_speed": med["base"]["speed"],
                    "new_speed": med["new"]["speed"],
                    "ratio": med["new"]["speed"] / med["base"]["speed"],
                    "pair_ratios": [n["speed"] / b["speed"] for b, n in zip(sides["base"], sides["new"])],
                    "base_compile_s": med["base"]["compile_s"],
                    "new_compile_s": med["new"]["compile_s"],
                    "runs": sides,
                    "variants": {
                        label: {
                            "flags": " ".join(flags),
                            **med[label],
                            "ratio": med[label]["speed"] / med["base"]["speed"],
                        }
                        for label, flags in args.variant
                        if label in sides
                    },
                }
                result["cases"].append(row)
                write_json(f"compare_{sha[:7]}", {**result, "complete": False}, args.out)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base_tree)], cwd=ROOT, capture_output=True)
    print(f"\n{head} against {args.base} ({sha[:10]}), {args.rounds} interleaved rounds; machine: {result['machine']}")
    for row in result["cases"]:
        row["pairs"] = ", ".join(f"{p:.2f}" for p in row["pair_ratios"])
    print_table(
        result["cases"],
        [
            ("case", "case"),
            ("unit", "unit"),
            ("base_speed", "base"),
            ("new_speed", "new"),
            ("ratio", "new / base"),
            ("pairs", "pair ratios"),
            ("base_compile_s", "base compile s"),
            ("new_compile_s", "new compile s"),
        ],
    )
    for row in result["cases"]:
        del row["pairs"]
        for label, v in row["variants"].items():
            print(
                f"{row['case']} {label} ({v['flags']}): {v['speed']:.4g}, {v['ratio']:.2f}x the base, "
                f"compile {v['compile_s']:.1f} s"
            )
    print(f"wrote {write_json(f'compare_{sha[:7]}', {**result, 'complete': True}, args.out)}")


if __name__ == "__main__":
    main()
