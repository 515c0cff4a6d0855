"""Stabilizing, distributed magnitude-and-direction GNN policies (MAD-GNN) in pure JAX.

Import note (XLA:CPU). The CPU runtime's concurrency-optimized thunk scheduler intermittently
wedges (every thread idle, the result never ready) on the vmapped policy programs here: a
2-seed vmapped policy step hung in 3 of 16 runs and the vmapped trainer in every run, against 0
of 16 and 0 of 4 with the scheduler off. So unless ``MAD_GNN_KEEP_XLA_FLAGS`` is set, importing
this package before JAX starts its backend adds ``--xla_cpu_enable_concurrency_optimized_scheduler=false``
to ``XLA_FLAGS``. It only concerns the CPU backend.
"""
import os as _os

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if not _os.environ.get("MAD_GNN_KEEP_XLA_FLAGS") and _FLAG.split("=")[0] not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
