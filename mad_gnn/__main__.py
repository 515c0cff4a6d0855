"""``python -m mad_gnn <command>``: the same program as the ``mad-gnn`` console script
(``experiments.commands.cli``)."""
import sys

from experiments.commands.cli import main

sys.exit(main())
