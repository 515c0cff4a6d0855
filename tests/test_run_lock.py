"""One writer per run directory (``mad_gnn.run_lock``): a second process is refused at once, naming
the holder; a holder killed with SIGKILL leaves the directory free at once; and end to end, of two
``train`` commands started together on one fresh run, one trains and the other is refused with
one line (exit 2), and ``--resume`` continues the run at once after the trainer is killed."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from mad_gnn import checkpoint as ckpt
from mad_gnn.run_lock import RunLockedError, hold, lock_path
from tests.tiny import tiny_command_line

ROOT = pathlib.Path(__file__).resolve().parents[1]

HOLDER = textwrap.dedent("""
    import os, sys, time
    from mad_gnn.run_lock import hold, lock_path
    with hold(sys.argv[1]):
        if sys.argv[2] == "empty":  # as if killed between taking the lock and writing its name
            os.truncate(lock_path(sys.argv[1]), 0)
        print("held", flush=True)
        time.sleep(600)
""")


def start_holder(run_dir, mode="name") -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(run_dir), mode],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    assert line == "held\n", (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc


def kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def test_a_second_process_is_refused_naming_the_holder_and_a_killed_holder_frees_the_run_at_once(tmp_path):
    run = tmp_path / "runs" / "a"
    holder = start_holder(run)
    try:
        t0 = time.monotonic()
        with pytest.raises(RunLockedError) as refused:
            with hold(run):
                pass
        assert time.monotonic() - t0 < 0.5  # at once: the holder's name is there
        message = str(refused.value)
        assert isinstance(refused.value, ckpt.CheckpointError) and "\n" not in message
        assert f"process {holder.pid} on host " in message and f"kill {holder.pid}" in message
        assert message.startswith(f"{run} is in use: ") and "wait for that one to finish" in message
        assert json.loads(lock_path(run).read_text())["pid"] == holder.pid
    finally:
        kill(holder)  # SIGKILL: the kernel releases the flock with the process
    t0 = time.monotonic()
    with hold(run) as path:  # free at once; the dead holder's name in the file is no lock
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert time.monotonic() - t0 < 0.5
    assert lock_path(run).read_text() == ""  # kept (never deleted), and empty: nobody holds it
    assert not run.exists()  # the lock lives beside the run directory and writes nothing into it


def test_a_lock_file_without_a_holder_s_name_neither_locks_nor_breaks_the_refusal(tmp_path):
    run = tmp_path / "b"
    lock_path(run).write_text('{"pid": 12')  # cut short, no process holds it
    with hold(run):
        pass
    holder = start_holder(run, "empty")
    try:
        with pytest.raises(RunLockedError, match=r"is in use: another process \(its lock file .* names none yet\)"):
            with hold(run):
                pass
    finally:
        kill(holder)


# N=2 without obstacles, 2 episodes per update, one gradient step, a checkpoint after each of 6
# updates, tests/tiny.py's small policy (as test_damaged_runs' tiny run)
TINY = tiny_command_line(6)


def test_two_trains_of_one_run_one_is_refused_naming_the_other_and_a_resume_after_kill_9_runs(tmp_path):
    argv = [sys.executable, "-m", "mad_gnn.cli.train", *TINY, "--runs-dir", str(tmp_path / "runs"), "--name", "tiny"]
    run = tmp_path / "runs" / "tiny"
    logs = [(open(tmp_path / f"out{i}", "w+"), open(tmp_path / f"err{i}", "w+")) for i in (0, 1)]
    procs = [subprocess.Popen(argv, cwd=ROOT, stdout=out, stderr=err) for out, err in logs]
    try:
        deadline = time.monotonic() + 300
        while all(p.poll() is None for p in procs) and time.monotonic() < deadline:
            time.sleep(0.1)
        ended = [i for i, p in enumerate(procs) if p.poll() is not None]
        assert len(ended) == 1, [(tmp_path / f"err{i}").read_text()[-2000:] for i in (0, 1)]
        (refused,), trainer = ended, procs[1 - ended[0]]
        err = (tmp_path / f"err{refused}").read_text()
        assert procs[refused].returncode == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {run} is in use: process {trainer.pid} on host "), err
        assert f"(kill {trainer.pid})" in lines[0] and "Traceback" not in err
        while ckpt.latest_step(run) is None and trainer.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)  # the other trains: its first checkpoint
        assert ckpt.latest_step(run) is not None, (tmp_path / f"err{1 - refused}").read_text()[-3000:]
    finally:
        for p in procs:
            kill(p)
        for f in (f for pair in logs for f in pair):
            f.close()
    t0 = time.monotonic()
    done = subprocess.run(argv + ["--resume"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"resumed {run} from update " in done.stdout, done.stdout
    assert sorted({r["update"] for r in ckpt.read_metrics(run)}) == [1, 2, 3, 4, 5, 6]
    print(f"resume after kill -9: {time.monotonic() - t0:.1f} s")
