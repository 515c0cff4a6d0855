"""XLA:CPU flags for the vmapped programs of this library, and the guard that they are in force.

The CPU runtime's concurrency-optimized thunk scheduler intermittently wedges (every thread idle,
the result never ready) on the vmapped policy programs here: a 2-seed vmapped policy step hung in
3 of 16 runs and the vmapped trainer in every run, against 0 of 16 and 0 of 4 with the scheduler
off. ``use_safe_cpu_scheduler()`` turns it off; it takes effect only before JAX starts its backend
(before the first computation). Importing ``mad_gnn`` calls it when JAX's backend has not started
yet (the commands and the tests call it too), so a program that imports ``mad_gnn`` (or any of its
modules) before its first computation needs nothing else; ``MAD_GNN_KEEP_XLA_FLAGS=1`` opts out
and leaves ``XLA_FLAGS`` as it is.

``check_cpu_scheduler(what)`` is called by the library's entry points that build programs
(``policy.make_policy``, ``ppo.make_trainer``/``make_train``, ``rollout.rollout``,
``evaluate.evaluate``): where JAX's CPU backend started without the flag (a program that computed
before importing ``mad_gnn``), it raises a ``RuntimeError`` naming the fix instead of letting the
program hang.

``use_compilation_cache()`` keeps compiled programs on disk across processes (JAX's persistent
compilation cache), so that a second run of a command starts at once instead of compiling again;
the commands call it too.
"""

from __future__ import annotations

import os
import pathlib
import sys

SAFE_CPU_SCHEDULER = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
KEEP_XLA_FLAGS = "MAD_GNN_KEEP_XLA_FLAGS"  # set (not empty): the library leaves XLA_FLAGS alone and checks nothing


def _kept() -> bool:
    return bool(os.environ.get(KEEP_XLA_FLAGS))


def use_safe_cpu_scheduler() -> None:
    """Add ``SAFE_CPU_SCHEDULER`` to ``XLA_FLAGS`` unless the variable already sets that flag or
    ``MAD_GNN_KEEP_XLA_FLAGS`` is set. It only concerns the CPU backend, and only takes effect
    before JAX's backend starts. Importing ``mad_gnn`` calls it where the backend has not started."""
    flags = os.environ.get("XLA_FLAGS", "")
    if _kept() or SAFE_CPU_SCHEDULER.split("=")[0] in flags:
        return
    os.environ["XLA_FLAGS"] = (flags + " " + SAFE_CPU_SCHEDULER).strip()


# XLA_FLAGS as JAX's CPU backend saw it when it started, recorded by a backend-initialization hook
# that check_cpu_scheduler registers while the backend has not started (None: not recorded).
_FLAGS_AT_START: list = [None]
_HOOKED: list = [False]


def _record_flags(backend) -> None:
    if getattr(backend, "platform", None) == "cpu":
        _FLAGS_AT_START[0] = os.environ.get("XLA_FLAGS", "")


def check_cpu_scheduler(what: str = "this program") -> None:
    """Raise ``RuntimeError`` where JAX's default backend is the CPU and it started without
    ``SAFE_CPU_SCHEDULER``'s flag in ``XLA_FLAGS``: the vmapped programs of this library would hang
    on it, silently. ``what`` names the caller in the message. Cheap (the library calls it at every
    program it builds); it never starts the backend: before the backend starts it returns (the flag,
    set on importing ``mad_gnn``, is read when it starts). ``MAD_GNN_KEEP_XLA_FLAGS`` turns it off."""
    if _kept():
        return
    xb = sys.modules.get("jax._src.xla_bridge")
    if xb is None:
        return
    if not xb.backends_are_initialized():
        if not _HOOKED[0] and hasattr(xb, "register_backend_initialization_hook"):
            _HOOKED[0] = True
            xb.register_backend_initialization_hook(_record_flags)
        return
    flags = _FLAGS_AT_START[0]
    if flags is None:
        flags = os.environ.get("XLA_FLAGS", "")
    name = SAFE_CPU_SCHEDULER.split("=")[0]
    if name in flags or xb.get_backend().platform != "cpu":
        return
    raise RuntimeError(
        f"{what}: JAX's CPU backend started without {SAFE_CPU_SCHEDULER} in XLA_FLAGS, and XLA:CPU's "
        f"concurrency-optimized scheduler hangs this library's vmapped programs (silently, for ever). "
        f"Import mad_gnn (or call mad_gnn.xla.use_safe_cpu_scheduler()) before JAX's first computation, "
        f"or start the program with XLA_FLAGS={SAFE_CPU_SCHEDULER}; {KEEP_XLA_FLAGS}=1 takes the risk "
        f"and turns this check off"
    )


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
