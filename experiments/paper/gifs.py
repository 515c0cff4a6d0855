"""The paper's GIFs (``make paper-gifs``): one deterministic episode at N = 5 and 20 of ours and of
no-stability, each from its paper run in ``--runs-dir`` or, where there is none, from the checkpoint
the repository ships (``experiments.paper.runs.resolve``). The same ``--seed`` gives both the same
episode. Other arguments go to ``mad-gnn gif``."""

from __future__ import annotations

import argparse
import sys

from experiments.paper.runs import resolve
from mad_gnn.cli import gif, prepare


def main(argv=None) -> int:
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs-dir", default="runs", help="where make paper-runs trains")
    ap.add_argument("--variants", nargs="+", default=["mad_gnn", "no_stability"])
    args, rest = ap.parse_known_args(argv)
    for variant in args.variants:
        try:
            run = resolve(args.runs_dir, variant)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        if run is not None and (rc := gif.main(["--run", str(run), *rest])):
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
