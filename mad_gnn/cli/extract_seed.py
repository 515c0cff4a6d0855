"""Write one seed of a multi-seed run as a run directory of its own (how the shipped policies are made).

``mad-gnn extract-seed --run ~/runs/paper_mad_gnn_n5_s5 --seed 0 --out experiments/checkpoints/mad_gnn_n5``

The new directory holds that seed's latest checkpoint (or ``--step``), its metrics and the config with
``num_seeds`` 1, so ``make evaluate RUN_DIR=...``, ``--resume`` and the paper scripts take it as they
take any run. ``--out`` must not exist: nothing is overwritten.
"""

from __future__ import annotations

import argparse
import sys

from mad_gnn.cli import prepare
from mad_gnn.run import extract_seed


def main(argv=None):
    prepare()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="the multi-seed run directory")
    ap.add_argument("--seed", type=int, default=0, help="which of its seeds (default 0)")
    ap.add_argument("--out", required=True, help="the new run directory (must not exist)")
    ap.add_argument("--step", type=int, default=None, help="the checkpoint's update (default: the latest)")
    args = ap.parse_args(argv)
    try:
        out = extract_seed(args.run, args.seed, args.out, args.step)
    except ValueError as e:  # CheckpointError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote seed {args.seed} of {args.run} to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
