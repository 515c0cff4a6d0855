"""``mad-gnn <command> ...`` (or ``python -m mad_gnn <command> ...``): the user commands in one program.

    mad-gnn train --system power_grid --n 10 --seeds 3      train a policy (``make train``)
    mad-gnn train --system my_pkg.platoon:Platoon --n 4     train on a system of your own (module:CLASS
                                                             or path/to/file.py:CLASS)
    mad-gnn evaluate --run runs/<name> --n 5 10 50           evaluate a run on other team sizes
    mad-gnn evaluate --run runs/<name> --controller base     the base controller alone, same episodes
    mad-gnn gif --run runs/<name> --n 5 20                   one episode per team size, drawn
    mad-gnn extract-seed --run runs/<name> --seed 0 --out D  one seed of a run as a run of its own
    mad-gnn copy-run runs/<name> /elsewhere/<name>           move or keep a run, resumable there

``mad-gnn <command> --help`` gives each command's flags.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "train": "train",
    "evaluate": "evaluate",
    "gif": "gif",
    "extract-seed": "extract_seed",
    "copy-run": "copy_run",
}


def prepare() -> None:
    """What every command sets before JAX starts: the safe XLA:CPU scheduler (``mad_gnn.xla``) and
    the persistent compilation cache (``MAD_GNN_CACHE=0`` turns it off), so that a command run a
    second time does not compile again."""
    from mad_gnn.xla import use_compilation_cache, use_safe_cpu_scheduler

    use_safe_cpu_scheduler()
    use_compilation_cache()


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: no command {name!r}; the commands are {', '.join(COMMANDS)} (mad-gnn --help)", file=sys.stderr)
        return 2
    # imported on demand, so that `mad-gnn copy-run` does not pay for what `train` needs
    module = importlib.import_module(f"mad_gnn.cli.{COMMANDS[name]}")
    sys.argv = [f"mad-gnn {name}", *rest]  # argparse's usage line names the subcommand
    return module.main(rest) or 0


if __name__ == "__main__":
    sys.exit(main())
