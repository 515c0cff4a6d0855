"""One writer per run directory: ``with hold(run_dir): ...`` trains into it, or refuses at once.

The lock is an exclusive, non-blocking ``fcntl.flock`` on a lock file beside the run directory,
``<parent>/.<name>.writer.lock`` (``lock_path``). Beside, not inside: a refused or failed run leaves the
run directory as it was, byte for byte, and ``copy_run`` and copies of it never carry one. The
kernel releases a flock with its process, ``kill -9`` included, so a killed run's directory is
free at once; the file's content (the holder's pid, host, start time and command line, JSON) only
describes the holder for the message of a refused process and is never taken for a lock. The file
is kept on release (deleting a flock file races with a process opening it) and emptied.

Readers (``copy_run``, ``extract_seed``, ``load_run``, evaluation) take no lock: they work while a
run trains. A multi-process run takes it in process 0 alone (``run.train_run``).
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import pathlib
import shlex
import socket
import sys
import time

from mad_gnn.checkpoint import CheckpointError


class RunLockedError(CheckpointError):
    """Another process trains into the run directory; the message (one line) names it and what to do."""


def lock_path(run_dir) -> pathlib.Path:
    """The lock file of ``run_dir``: ``.<name>.writer.lock`` beside it, its path resolved so that
    two spellings of one directory share it (not ``.<name>.lock``, which a launcher such as
    ``experiments/paper/sweep_cpu.sh`` holds itself while its child trains)."""
    run_dir = pathlib.Path(run_dir).expanduser().resolve()
    return run_dir.parent / f".{run_dir.name}.writer.lock"


def _holder_info() -> dict:
    return {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "since": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": list(getattr(sys, "orig_argv", None) or [sys.executable, *sys.argv]),
    }


def read_holder(path, wait_s: float = 1.0) -> dict | None:
    """What the lock file at ``path`` says of its holder, or ``None`` where it says nothing whole
    (empty, cut short, not JSON). A process that has just taken the lock writes it at once, so an
    empty file is read again for up to ``wait_s`` seconds."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            info = json.loads(pathlib.Path(path).read_text())
            if isinstance(info, dict) and "pid" in info:
                return info
        except (OSError, ValueError):
            pass
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.05)


def _describe(info: dict | None, path: pathlib.Path) -> str:
    """The holder, in the words of a refusal (one line)."""
    if info is None:
        return f"another process (its lock file {path} names none yet)"
    command = info.get("command")
    command = shlex.join(map(str, command)) if isinstance(command, list) else str(command or "")
    command = command.replace("\r", "\\r").replace("\n", "\\n")
    if len(command) > 200:
        command = command[:197] + "..."
    return (
        f"process {info.get('pid', '?')} on host {info.get('host', '?')}, since {info.get('since', '?')} "
        f"({command + '; ' if command else ''}lock file {path})"
    )


@contextlib.contextmanager
def hold(run_dir):
    """Hold ``run_dir``'s lock for the block (creating its parent directory if needed), or raise
    ``RunLockedError`` at once where another process holds it, naming that process (pid, host,
    since when), the run directory and what to do."""
    run_dir = pathlib.Path(run_dir)
    path = lock_path(run_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            info = read_holder(path)
            pid = info.get("pid") if info else None
            raise RunLockedError(
                f"{run_dir} is in use: {_describe(info, path)} trains into it. One process at a time "
                f"writes a run directory: wait for that one to finish, or stop it"
                f"{f' (kill {pid})' if pid is not None else ''}; its lock goes with it, so --resume then "
                f"continues the run at once"
            ) from None
        data = (json.dumps(_holder_info()) + "\n").encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)  # still held: no process reads a holder that has gone
    finally:
        os.close(fd)  # releases the flock
