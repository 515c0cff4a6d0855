"""XLA:CPU flags for the vmapped programs of this library; the library itself sets none on import.

The CPU runtime's concurrency-optimized thunk scheduler intermittently wedges (every thread idle,
the result never ready) on the vmapped policy programs here: a 2-seed vmapped policy step hung in
3 of 16 runs and the vmapped trainer in every run, against 0 of 16 and 0 of 4 with the scheduler
off. ``use_safe_cpu_scheduler()`` turns it off; call it before JAX starts its backend (before the
first computation). The commands (``python -m experiments.*``) and the tests call it; a program of
your own that vmaps the trainer on a CPU should too, or set ``XLA_FLAGS`` itself.

``use_compilation_cache()`` keeps compiled programs on disk across processes (JAX's persistent
compilation cache), so that a second run of a command starts at once instead of compiling again;
the commands call it too.
"""
from __future__ import annotations

import os
import pathlib
import sys

SAFE_CPU_SCHEDULER = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def use_safe_cpu_scheduler() -> None:
    """Add ``SAFE_CPU_SCHEDULER`` to ``XLA_FLAGS`` unless the variable already sets that flag or
    ``MAD_GNN_KEEP_XLA_FLAGS`` is set. It only concerns the CPU backend, and only takes effect
    before JAX's backend starts."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("MAD_GNN_KEEP_XLA_FLAGS") or SAFE_CPU_SCHEDULER.split("=")[0] in flags:
        return
    os.environ["XLA_FLAGS"] = (flags + " " + SAFE_CPU_SCHEDULER).strip()


DEFAULT_CACHE = pathlib.Path.home() / ".cache" / "mad_gnn" / "xla"


def use_compilation_cache(directory=None):
    """Turn on JAX's persistent compilation cache in ``directory`` (default: ``$JAX_COMPILATION_CACHE_DIR``,
    else ``~/.cache/mad_gnn/xla``) and return it, or ``None`` where ``MAD_GNN_CACHE=0`` turns it off.
    Entries are keyed by the program, the XLA flags, the backend and the jax version, so a stale one
    is never used; programs that compile in under a second are not kept. Call it before the first
    compilation. ``MAD_GNN_CACHE=0`` turns JAX's cache off, even where an inherited
    ``JAX_COMPILATION_CACHE_DIR`` would turn it on."""
    if os.environ.get("MAD_GNN_CACHE", "1") == "0":
        # off, and off for JAX too: a cache directory inherited from a parent process would turn it on
        if "jax" in sys.modules:
            sys.modules["jax"].config.update("jax_enable_compilation_cache", False)
        else:
            os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"
        return None
    directory = str(directory or os.environ.get("JAX_COMPILATION_CACHE_DIR") or DEFAULT_CACHE)
    if "jax" in sys.modules:
        sys.modules["jax"].config.update("jax_compilation_cache_dir", directory)
    else:  # JAX reads it when it starts; a script that never compiles does not pay for importing JAX
        os.environ["JAX_COMPILATION_CACHE_DIR"] = directory
    return directory
