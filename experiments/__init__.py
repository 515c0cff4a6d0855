"""The scripts that run from a checkout (not installed with the library): the paper's reproduction
(``paper/``), benchmarks (``benchmarks/``) and research probes (``research/``); ``python -m
experiments.<package>.<script>`` from the repository root. Importing the package, or any of its
modules, changes nothing: no XLA flag, no JAX setting, no compilation cache. Each script sets what it
needs when it runs, at the start of its ``main``: the paper scripts and the probes call
``mad_gnn.cli.prepare()`` (the safe XLA:CPU scheduler and the persistent compilation cache, as the
commands do; ``MAD_GNN_CACHE=0`` turns the cache off), the benchmarks ``benchmarks.compile_cold()``
(the cache off). The modules that import ``mad_gnn`` get its one flag, set on importing it."""
