"""The user commands, one module each, reachable as ``mad-gnn <command>`` (``experiments.commands.cli``):
train, evaluate, gif, extract-seed, copy-run. They import the library and the systems only, never
a benchmark, a probe or the paper's scripts."""
