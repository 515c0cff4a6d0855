"""Multi-process training, really run: two ``mad_gnn.cli.train --distributed`` processes on this
machine, joined by JAX's own runtime (``jax.distributed``, CPU collectives over gloo), each with 2
virtual CPU devices, training the 4 seeds of the tests' tiny problem (tests/tiny.py).

Compiling the training program costs most of the time here (about 40 s of CPU per process at
the tests' XLA level), so the main test makes do with three launches: a two-process run, then the
single-process reference beside a two-process resume that is killed half-way.
"""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import pytest

from mad_gnn import distributed as dist
from tests.tiny import TINY, policy_flags

ROOT = pathlib.Path(__file__).resolve().parents[1]
STEPS = TINY.steps_per_update
# the tiny problem as flags (one team size for every seed: the command line has one num_agents)
TINY_FLAGS = (
    [
        f
        for k in (
            "num_agents",
            "env.max_agents",
            "env.num_obstacles",
            "num_envs",
            "num_minibatches",
            "update_epochs",
            "num_seeds",
        )
        for f in ("--" + k.replace("_", "-"), str(TINY.to_flat()[k]))
    ]
    + policy_flags(TINY.policy)
    + ["--checkpoint-every", "1"]
)
LIMIT_S = 600  # per launch: generous for a loaded 2-core machine; a hang fails here instead of blocking


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def environment(devices: int, cache) -> dict:
    flags = " ".join(
        f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROC", "JAX_PROCESS"))}
    return {
        **env,
        "JAX_PLATFORMS": "cpu",
        "JAX_CPU_COLLECTIVES_IMPLEMENTATION": "gloo",
        "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count={devices}",
        # the resume below loads what the first run compiled instead of compiling it again
        "JAX_COMPILATION_CACHE_DIR": str(cache),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
    }


class Proc:
    """One ``mad_gnn.cli.train`` process, its output in files (pipes could fill and block it)."""

    def __init__(self, tmp, label, args, devices=2, cwd=ROOT):
        self.out, self.err = tmp / f"{label}.out", tmp / f"{label}.err"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.p = subprocess.Popen(
                [sys.executable, "-m", "mad_gnn.cli.train", *args],
                cwd=cwd,
                stdout=out,
                stderr=err,
                env=environment(devices, tmp / "jax_cache"),
            )
        self.t0 = time.monotonic()

    def wait(self, timeout=LIMIT_S) -> int:
        try:
            return self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            raise AssertionError(f"still running after {timeout} s:\n{self.log()}") from None

    def log(self) -> str:
        return f"--- stdout\n{self.out.read_text()[-3000:]}\n--- stderr\n{self.err.read_text()[-3000:]}"


def pair(tmp, label, args, devices=2, per_process=None, cwds=(ROOT, ROOT), **distributed):
    """Two processes of one distributed run (``per_process[i]``: extra flags for process i, ``cwds[i]``
    its working directory)."""
    port = free_port()
    return [
        Proc(
            tmp,
            f"{label}{i}",
            [
                *args,
                "--distributed",
                "--coordinator",
                f"localhost:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
                *(per_process[i] if per_process else []),
                *(x for k, v in distributed.items() for x in (f"--{k.replace('_', '-')}", str(v))),
            ],
            devices,
            cwds[i],
        )
        for i in range(2)
    ]


def finish(procs, timeout=LIMIT_S):
    for p in procs:
        rc = p.wait(timeout)
        assert rc == 0, f"exit {rc}\n{p.log()}"


def rows(run_dir):
    return [
        {k: v for k, v in json.loads(line).items() if k != "wall_time"}
        for line in (run_dir / "metrics.jsonl").read_text().splitlines()
    ]


# two processes compile the tiny trainer four times (about 145 s of a 2-core machine alone, 277 s
# loaded): behind the slow marker, `make test-slow`; the start-up test below stays in the default suite
@pytest.mark.slow
def test_two_processes_train_like_one_resume_and_fail_cleanly_when_one_dies(tmp_path):
    runs = tmp_path / "runs"
    base = [*TINY_FLAGS, "--runs-dir", str(runs)]
    two = pair(tmp_path, "two", [*base, "--name", "two", "--total-env-steps", str(2 * STEPS)], init_timeout=300)
    finish(two)
    # process 0 alone writes: one metrics file, and process 1 printed nothing of the run
    assert sorted(p.name for p in (runs / "two").rglob("*.jsonl*")) == ["metrics.jsonl"]
    assert (runs / "two" / "learning_curve.png").exists() and (runs / "two" / "config.json").exists()
    assert sorted(p.name for p in (runs / "two" / "checkpoints").iterdir()) == ["1", "2"]
    assert "seed axis sharded over 4 devices in 2 processes" in two[0].out.read_text()
    assert "done in" not in two[1].out.read_text() and "sharded" not in two[1].out.read_text()
    assert "update 2/2" in two[0].err.read_text() and "update" not in two[1].err.read_text()  # the bar
    first = rows(runs / "two")

    # The reference: one process whose 4 virtual devices hold the 4 seeds as the two processes'
    # devices do. XLA partitions the same program over the same 4-device mesh in both, so every
    # device runs the same code on the same seed's data, and the results are bitwise equal: the
    # tolerance is 0, since float32 rounding could only differ where the computations do, and
    # none do (the process boundary only carries the gathers). A seed on the wrong device, a wrong
    # key or a state not restored exactly shows as a difference. (Against one device holding all
    # 4 seeds, results agree only to float32 rounding, as XLA:CPU picks kernels, so summation
    # orders, by shape: test_ppo.test_sharded_sweep_equals_unsharded bounds that step.)
    # It compiles alongside the resume's process 1, which cannot use the persistent compilation
    # cache (only process 0 writes it), while process 0 loads its program from there.
    ref = Proc(
        tmp_path, "ref", [*base, "--name", "ref", "--total-env-steps", str(3 * STEPS), "--no-progress"], devices=4
    )
    # resume with a longer budget, same layout; once the resumed run has written its first
    # checkpoint (update 3), kill process 1: process 0 must stop with a clear error, not hang
    two = pair(
        tmp_path,
        "resume",
        [*base, "--name", "two", "--resume", "--total-env-steps", str(40 * STEPS)],
        init_timeout=300,
        heartbeat_timeout=60,
    )
    deadline = time.monotonic() + LIMIT_S
    while not (runs / "two" / "checkpoints" / "3").is_dir():
        assert all(p.p.poll() is None for p in two), "\n".join(p.log() for p in two)
        assert time.monotonic() < deadline, "no checkpoint 3 from the resumed run\n" + two[0].log()
        time.sleep(0.2)
    two[1].p.send_signal(signal.SIGKILL)
    killed = time.monotonic()
    rc = two[0].wait(timeout=120)
    took = time.monotonic() - killed
    err = two[0].err.read_text()
    assert rc != 0, two[0].log()
    # ours (a failed gather or checkpoint barrier), or JAX's own if its heartbeat check came first
    assert "lost contact with the other processes" in err or "another task died" in err, two[0].log()
    assert took < 60, took
    assert "resumed" in two[0].out.read_text() and "from update 2" in two[0].out.read_text()

    finish([ref])
    want = rows(runs / "ref")
    assert len(want) == 3 * 4
    assert first == want[:8]
    assert rows(runs / "two")[:12] == want  # update 3 ran from the restored state, bit for bit


def test_bad_layouts_fail_at_start_up_naming_the_problem(tmp_path):
    base = [*TINY_FLAGS, "--runs-dir", str(tmp_path / "runs"), "--total-env-steps", str(STEPS)]
    uneven = pair(tmp_path, "uneven", [*base, "--name", "uneven", "--num-seeds", "6"])
    disagree = pair(tmp_path, "disagree", [*base, "--name", "disagree"], per_process=[[], ["--lr", "1e-3"]])
    # the same --runs-dir on two disks: a relative path from two working directories (as two
    # hosts, each with a disk of its own, would see one path)
    homes = [tmp_path / "host0", tmp_path / "host1"]
    for h in homes:
        h.mkdir()
    unshared = pair(
        tmp_path,
        "unshared",
        [*TINY_FLAGS, "--runs-dir", "runs", "--total-env-steps", str(STEPS), "--name", "unshared"],
        cwds=homes,
    )
    # one process of two, alone: process 1 finds no coordinator, process 0 waits for process 1
    alone = [
        Proc(
            tmp_path,
            f"alone{i}",
            [
                *base,
                "--name",
                f"alone{i}",
                "--distributed",
                "--coordinator",
                f"localhost:{free_port()}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
                "--init-timeout",
                "5",
            ],
        )
        for i in (1, 0)
    ]
    for p in uneven + disagree:
        assert p.wait() == 2, p.log()
    for p in uneven:
        assert (
            "num_seeds (6) must be a multiple of the global device count (4 = 2 processes x 2 devices)"
            in p.err.read_text()
        ), p.log()
    for p in disagree:
        assert "disagree" in p.err.read_text() and "lr: this process" in p.err.read_text(), p.log()
    for p in unshared:  # found before anything is written, on a fresh run, by both processes
        assert p.wait() == 2, p.log()
        assert (
            "process(es) [1] do not see the file process 0 wrote into the run directory runs/unshared"
            in p.err.read_text()
        ), p.log()
    assert [p.name for p in (homes[0] / "runs" / "unshared").iterdir()] == []  # the probe is removed
    assert not (homes[1] / "runs").exists()
    for p, what in zip(alone, ("could not reach the coordinator", "not every process connected")):
        assert p.wait() == 3, p.log()
        assert what in p.err.read_text() and "within 5 s" in p.err.read_text(), p.log()
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("checkpoints"))


@pytest.mark.parametrize(
    "flags, environ",
    [
        (["--num-processes", "2", "--process-id", "0"], {}),
        ([], {"SLURM_STEP_NUM_TASKS": "4"}),
        ([], {"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}),
        ([], {"JAX_NUM_PROCESSES": "two"}),
    ],
)
def test_a_multi_process_launch_without_distributed_is_refused_before_it_writes(
    tmp_path, monkeypatch, capsys, flags, environ
):
    """N copies of the command without --distributed would each train into the same run directory;
    the command line refuses at once, naming what it saw, and writes nothing."""
    from mad_gnn.cli import train

    for name in (
        "JAX_NUM_PROCESSES",
        "JAX_PROCESS_ID",
        "SLURM_STEP_NUM_TASKS",
        "OMPI_COMM_WORLD_SIZE",
        "PMI_SIZE",
        "JAX_COORDINATOR_ADDRESS",
    ):
        monkeypatch.delenv(name, raising=False)
    for name, value in environ.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(SystemExit) as e:
        train.main([*TINY_FLAGS, "--runs-dir", str(tmp_path / "runs"), "--name", "x", *flags])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--distributed is not set" in err and (flags[0] if flags else next(iter(environ))) in err
    assert not (tmp_path / "runs").exists()
    # a batch script's own environment (SLURM_NTASKS without a job step) is one process
    assert dist.multi_process_launch(environ={"SLURM_NTASKS": "4"}) is None
    # a mistyped JAX variable is named, not read as one process
    assert "JAX_PROCESS_ID='1st', which is not a whole number" in dist.multi_process_launch(
        environ={"JAX_PROCESS_ID": "1st"}
    )


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q", "-p", "no:xdist"]))
