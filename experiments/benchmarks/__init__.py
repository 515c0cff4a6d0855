"""The benchmarks behind ``make bench-*`` and ``make profile-update``: medians over repeats, compile
time apart (``timing``), a Markdown table on stdout and JSON in ``experiments/results/``. They compile
cold: each benchmark's ``main`` turns off JAX's persistent compilation cache (``compile_cold``), which
an inherited ``JAX_COMPILATION_CACHE_DIR`` would turn on, so a compile time they report is what a first
run pays. Importing them changes no setting."""


def compile_cold() -> None:
    """Turn JAX's persistent compilation cache off in this process. Called by the benchmarks' ``main``,
    not on import: a process that imports a benchmark's functions (the tests do) keeps its cache, and
    the cache's key, which holds whether the cache is on, stays that of the commands it shares it with."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
