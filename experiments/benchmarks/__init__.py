"""The benchmarks behind ``make bench-*`` and ``make profile-update``: medians over repeats, compile
time apart (``timing``), a Markdown table on stdout and JSON in ``experiments/results/``. They compile
cold (the persistent compilation cache that ``experiments`` turns on is off here), so a compile time
they report is what a first run pays."""
import jax

jax.config.update("jax_enable_compilation_cache", False)
