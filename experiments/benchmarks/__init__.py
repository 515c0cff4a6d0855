"""The benchmarks behind ``make bench-*`` and ``make profile-update``: medians over repeats, compile
time apart (``timing``), a Markdown table on stdout and JSON in ``experiments/results/``."""
