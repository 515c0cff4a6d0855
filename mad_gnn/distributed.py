"""Multi-process runs on JAX's own distributed runtime: start-up, agreement checks, gathers.

Every process runs the same command; ``jax.distributed`` connects them through a coordinator
(process 0), after which ``jax.devices()`` lists every process's devices and one jitted program
runs over all of them (``mad_gnn.run`` shards the seed axis over that global device list). This
module adds what a run needs around that: a start-up that fails with a message naming the
problem (unreachable coordinator, disagreeing processes) instead of hanging or aborting, and the
gather of the sharded metrics to the host.

Failures surface as ``DistributedError``. The command line then leaves with ``os._exit``:
a normal exit runs ``jax.distributed.shutdown``, whose barrier waits for processes that are dead.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import threading
import time
from typing import Any, Optional

import jax
import numpy as np
from jax.experimental import multihost_utils

# JAX reads JAX_COORDINATOR_ADDRESS itself (and SLURM's / Open MPI's variables when auto-detecting);
# these two are the names orbax's and JAX's multi-process test launchers set
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
# JAX's own connect timeout runs this much longer than ours, so our message comes first
_JAX_GRACE_S = 15


class DistributedError(RuntimeError):
    """A multi-process run cannot go on (one process's view: the others may be gone)."""


class StartupError(DistributedError):
    """A bad layout, found by every process alike at the same point of the start-up (so they can
    all leave normally, through JAX's shutdown barrier)."""


def env_int(name: str) -> Optional[int]:
    value = os.environ.get(name)
    if value in (None, ""):
        return None
    try:
        return int(value)
    except ValueError:
        raise DistributedError(f"environment variable {name} must be an integer, got {value!r}") from None


def multi_process_launch(
    num_processes: Optional[int] = None, process_id: Optional[int] = None, environ=os.environ
) -> Optional[str]:
    """Why this process looks like one of several launched together, or ``None``.

    A launcher that starts N copies of a command (``srun``, ``mpirun``, a script that sets
    ``JAX_NUM_PROCESSES``) without ``--distributed`` would run N independent trainings into the same
    run directory, each overwriting the others' config, metrics and checkpoints; the command line
    refuses that. Only a job step's task count is read (``SLURM_STEP_NUM_TASKS``, set by ``srun``):
    ``SLURM_NTASKS`` is also set in a batch script that runs the command once.
    """
    reasons = []
    if num_processes not in (None, 1):
        reasons.append(f"--num-processes {num_processes}")
    if process_id not in (None, 0):
        reasons.append(f"--process-id {process_id}")
    # (variable, its value in a one-process launch, whether a value that is not a number is refused:
    # JAX's own variables are only ever set to launch several processes, so a typo must not pass)
    for name, single, strict in (
        (ENV_NUM_PROCESSES, 1, True),
        ("SLURM_STEP_NUM_TASKS", 1, False),
        ("OMPI_COMM_WORLD_SIZE", 1, False),
        ("PMI_SIZE", 1, False),
        (ENV_PROCESS_ID, 0, True),
    ):
        value = environ.get(name, "").strip()
        if value.isdigit() and int(value) > single:
            reasons.append(f"{name}={value}")
        elif value and not value.isdigit() and strict:
            reasons.append(f"{name}={value!r}, which is not a whole number")
    return ", ".join(reasons) or None


def initialize(
    coordinator: Optional[str] = None,
    num_processes: Optional[int] = None,
    process_id: Optional[int] = None,
    timeout_s: int = 300,
    heartbeat_s: int = 100,
) -> None:
    """``jax.distributed.initialize`` with a deadline that names the problem.

    Unset arguments come from ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``,
    else from JAX's cluster auto-detection (SLURM, Open MPI, ...). ``heartbeat_s``: how long a
    silent process is given before the others are told it died. Must run before anything touches
    a JAX backend. Raises ``DistributedError`` if the processes are not all connected within
    ``timeout_s``, naming the problem; JAX's own connect goes on blocking in a daemon thread and
    aborts the whole process about ``_JAX_GRACE_S`` (15 s) later, so the caller cannot retry: it
    should report the error and exit at once, as ``mad_gnn.cli.train`` does (``os._exit``).
    """
    num_processes = env_int(ENV_NUM_PROCESSES) if num_processes is None else num_processes
    process_id = env_int(ENV_PROCESS_ID) if process_id is None else process_id
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if coordinator is not None and ":" not in coordinator:
        raise DistributedError(f"coordinator address must be host:port, got {coordinator!r}")
    outcome: dict[str, BaseException] = {}

    def connect():
        try:
            jax.distributed.initialize(
                coordinator,
                num_processes,
                process_id,
                initialization_timeout=timeout_s + _JAX_GRACE_S,
                heartbeat_timeout_seconds=heartbeat_s,
            )
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
            outcome["error"] = e

    # connect() blocks in C++ (GIL released) and, at its own deadline, aborts the process; waiting
    # for it on a thread lets us give up first, with the address and the layout in the message
    thread = threading.Thread(target=connect, name="jax-distributed-connect", daemon=True)
    thread.start()
    thread.join(timeout_s)
    try:  # what JAX resolved (auto-detection fills these in, then connects), read for the message only
        state = jax._src.distributed.global_state  # noqa: SLF001
        if state.coordinator_address is not None:
            coordinator, process_id, num_processes = state.coordinator_address, state.process_id, state.num_processes
    except AttributeError:
        pass
    where = f"coordinator {coordinator or '(none given or detected)'}"
    who = "this process" if process_id is None else f"process {process_id} of {num_processes}"
    if thread.is_alive():
        if process_id == 0:
            raise DistributedError(
                f"{who}: not every process connected to the {where} within {timeout_s} s "
                "(--init-timeout); were they all started, with the same --num-processes "
                "and coordinator address, and distinct process ids?"
            )
        raise DistributedError(
            f"{who}: could not reach the {where} within {timeout_s} s (--init-timeout); "
            "is process 0 running, and is the address reachable from this host?"
        )
    if "error" in outcome:
        e = outcome["error"]
        raise DistributedError(
            f"{who}: jax.distributed.initialize failed ({where}): {e} (outside a cluster that "
            "JAX detects, such as SLURM or Open MPI, give --coordinator HOST:PORT, "
            "--num-processes and --process-id, or JAX_COORDINATOR_ADDRESS, "
            "JAX_NUM_PROCESSES and JAX_PROCESS_ID)"
        ) from e


def is_primary() -> bool:
    """Whether this process writes the run's files (process 0)."""
    return jax.process_index() == 0


def _digest(value: Any) -> int:
    """A 32-bit hash of a JSON-able value, the same on every host (unlike ``hash``)."""
    text = json.dumps(value, sort_keys=True, default=repr)
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little")


def gather(tree: Any, what: str) -> Any:
    """Every process's view of ``tree`` as host arrays: global arrays whole, host values stacked
    along a new leading process axis. A failure (a peer died) becomes ``DistributedError``."""
    try:
        if not _is_global(tree):
            return multihost_utils.process_allgather(tree, tiled=False)
        # The first collective over a device group must start on every process within 30 s (gloo
        # sets up its connections then: a process 45 s late fails it with DEADLINE_EXCEEDED), and
        # compiling can leave one process minutes behind (only process 0 writes the persistent
        # compilation cache). So meet first on the groups of the start-up check, whose collectives
        # wait as long as it takes (200 s measured).
        multihost_utils.sync_global_devices(what)
        return multihost_utils.process_allgather(tree, tiled=True)
    except Exception as e:  # noqa: BLE001 - gloo and the coordination service raise several types
        raise lost_contact(what, e) from e


def _is_global(tree) -> bool:
    leaves = jax.tree.leaves(tree)
    return bool(leaves) and all(isinstance(x, jax.Array) and not x.is_fully_addressable for x in leaves)


def lost_contact(what: str, error: BaseException) -> DistributedError:
    return DistributedError(
        f"process {jax.process_index()} of {jax.process_count()}: lost contact with the "
        f"other processes during {what} (most likely one of them died or was killed; "
        f"see its log): {str(error).strip().splitlines()[0] if str(error).strip() else error!r}"
    )


def check_agreement(fields: dict[str, Any], hints: Optional[dict[str, str]] = None) -> None:
    """Raise ``DistributedError`` naming every field whose value differs between processes.

    Each process contributes a 32-bit hash per field (two gathers of a few words: first the
    field names, so that differing code versions are told apart from differing values).
    ``hints``: an explanation to add when a given field differs.
    """
    if jax.process_count() == 1:
        return
    if len(jax.devices()) != jax.process_count() * jax.local_device_count():
        # a start-up problem like the ones below (checked before any collective, which would hang on
        # it); each process whose own count differs from the average raises, so the run never starts
        raise StartupError(
            f"process {jax.process_index()} has {jax.local_device_count()} devices, but the "
            f"{jax.process_count()} processes have {len(jax.devices())} in all: every process "
            "needs the same number of devices"
        )
    names = sorted(fields)
    schema = gather(np.array([len(names), _digest(names)], np.uint32), "the start-up check of the config")
    if len({tuple(row) for row in schema.tolist()}) > 1:
        raise StartupError(
            f"the processes have different config fields (field counts by process: "
            f"{schema[:, 0].tolist()}): is the same version of the code installed on every host?"
        )
    local = np.array([_digest(fields[k]) for k in names], np.uint32)
    every = gather(local, "the start-up check of the config")  # (processes, fields)
    differ = [k for j, k in enumerate(names) if len(set(every[:, j].tolist())) > 1]
    if differ:
        me = jax.process_index()
        detail = "; ".join(
            f"{k}: this process ({me}) has {fields[k]!r}, processes "
            f"{[p for p in range(every.shape[0]) if every[p, names.index(k)] != every[0, names.index(k)]]} "
            f"differ from process 0{(' (' + hints[k] + ')') if hints and k in hints else ''}"
            for k in differ
        )
        raise StartupError(f"the processes disagree on the run's configuration (compared by hash): {detail}")


def check_shared_dir(path, wait_s: float = 10.0) -> None:
    """Raise ``StartupError`` unless every process sees a file that process 0 writes into ``path``.

    Process 0 alone writes config.json and metrics, and every process writes its own shards of
    each checkpoint, so a run directory on a disk of each host's own would leave every host with
    a part of the run: the checkpoint-agreement check would only find that at the first resume.
    The probe is a fresh random name (no cached lookup can answer for it), looked for during
    ``wait_s`` (network filesystems may show a new file late), then removed. ``path`` is created
    on process 0 if missing."""
    if jax.process_count() == 1:
        return
    path = pathlib.Path(path)
    what = "the start-up check of the run directory"
    nonce = gather(np.frombuffer(os.urandom(8), np.uint32), what)[0]
    probe = path / f".shared-by-every-process-{int(nonce[0]):08x}{int(nonce[1]):08x}"
    if is_primary():
        path.mkdir(parents=True, exist_ok=True)
        probe.write_text(f"written by process 0 to check that every process sees {path}\n")
    gather(np.zeros(1, np.uint8), what)  # a barrier: the probe exists before anyone looks
    deadline = time.monotonic() + wait_s
    while not probe.exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    seen = gather(np.array([probe.exists()], np.uint8), what)[:, 0]
    if is_primary():
        probe.unlink(missing_ok=True)
    blind = [i for i, v in enumerate(seen.tolist()) if not v]
    if blind:
        raise StartupError(
            f"process(es) {blind} do not see the file process 0 wrote into the run directory {path}: "
            "it must be on a filesystem every host shares (give every process the same --runs-dir "
            "on a shared disk; a relative path is relative to each process's own working directory)"
        )


def global_array(host: np.ndarray, sharding) -> jax.Array:
    """A global array with ``sharding`` from a value every process holds whole (small: keys,
    team sizes, run ids); each process places only its own devices' slices."""
    host = np.asarray(host)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])
