"""Copy a run to another place: to move it to another machine or disk, or to keep a run under way
somewhere that outlives its machine.

``mad-gnn copy-run ~/runs/<name> /mnt/shared/runs/<name> [--update K]``

Copies the config, the checkpoint at ``--update`` (default: the latest complete one) and the
metrics up to it; ``mad-gnn train ... --runs-dir /mnt/shared/runs --name <name> --resume`` then
continues it there, bit-identically on the same kind of machine. The checkpoint is verified before
it is copied, the destination is swapped in whole once written, and a destination that holds
another run, or this one at or past that update, is never overwritten. Safe while the run trains.
"""

from __future__ import annotations

import argparse
import sys

from mad_gnn.cli import prepare
from mad_gnn.run import copy_run


def main(argv=None) -> int:
    prepare()
    ap = argparse.ArgumentParser(
        prog="mad-gnn copy-run", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("run", help="the run directory to copy")
    ap.add_argument("dest", help="where the copy goes (a new directory, or an older copy of the same run)")
    ap.add_argument(
        "--update", type=int, default=None, help="the checkpoint to copy (default: the latest complete one)"
    )
    args = ap.parse_args(argv)
    try:
        step = copy_run(args.run, args.dest, args.update)
    except ValueError as e:  # CheckpointError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    if step is None:
        print(f"{args.dest} is at or past that update already; left as it is")
    else:
        print(f"copied {args.run} at update {step} to {args.dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
