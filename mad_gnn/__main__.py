"""``python -m mad_gnn <command>``: the same program as the ``mad-gnn`` console script (``mad_gnn.cli``)."""

import sys

from mad_gnn.cli import main

sys.exit(main())
