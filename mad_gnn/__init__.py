"""Stabilizing, distributed magnitude-and-direction GNN policies (MAD-GNN) in pure JAX.

Importing the package sets one XLA:CPU flag, where JAX's backend has not started yet: the CPU
runtime's concurrency-optimized scheduler hangs the vmapped programs of this library, so
``mad_gnn.xla.use_safe_cpu_scheduler()`` adds ``--xla_cpu_enable_concurrency_optimized_scheduler=false``
to ``XLA_FLAGS`` (it only concerns the CPU backend). ``MAD_GNN_KEEP_XLA_FLAGS=1`` opts out and
leaves ``XLA_FLAGS`` as it is. Where the backend started without the flag (a program that computed
before importing ``mad_gnn``), the entry points that build programs raise a ``RuntimeError`` naming
the fix (``mad_gnn.xla.check_cpu_scheduler``). Nothing else changes on import.
"""

import sys as _sys

from mad_gnn import xla as _xla


def _backend_started() -> bool:
    """Whether JAX's backend has started; without importing JAX (not imported: it cannot have)."""
    if "jax" not in _sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # a JAX without it, or one still being imported
        return False


if not _backend_started():  # once it has, the flag would change nothing (and the check would pass wrongly)
    _xla.use_safe_cpu_scheduler()
