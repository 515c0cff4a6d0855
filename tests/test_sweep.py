"""experiments/paper/sweep_cpu.sh (``make paper-runs``): lanes share the variants, one process per run
directory, resumes. The trainer is replaced by a stub that records its arguments and CPU affinity."""

import fcntl
import os
import pathlib
import shutil
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
SWEEP = ROOT / "experiments" / "paper" / "sweep_cpu.sh"
STUB = """#!/usr/bin/env bash
# stands in for `python -m mad_gnn.cli.train ...`: records the call, "trains" for a moment
[ "$2" = "experiments.paper.runs" ] && exec "{python}" "$@"  # the sweep's bookkeeping runs for real
name=""; prev=""
for a in "$@"; do [ "$prev" = "--name" ] && name=$a; prev=$a; done
echo "$name $(taskset -cp $$ | sed 's/.*: //') $*" >> "{log}"
sleep {seconds}
mkdir -p "{runs}/$name/checkpoints"
"""
# the sweep sees every core of the machine, as `make paper-runs` does, not this xdist worker's share
# of them (tests/conftest.py pins each worker)
MACHINE_CORES = [int(c) for c in os.environ.get("MAD_GNN_TEST_CORES", "").split(",") if c] or sorted(
    os.sched_getaffinity(0)
)


def on_every_core():
    """``preexec_fn`` of a subprocess that runs on MACHINE_CORES."""
    os.sched_setaffinity(0, MACHINE_CORES)


def sweep(tmp_path, train_seconds=0, **env):
    """Runs the sweep with the stub trainer, which "trains" for ``train_seconds``: (result, calls)."""
    runs, log = tmp_path / "runs", tmp_path / "calls.log"
    stub = tmp_path / "python"
    stub.write_text(STUB.format(log=log, runs=runs, python=sys.executable, seconds=train_seconds))
    stub.chmod(0o755)
    # nothing shipped and nothing parked unless a test puts it there (the repository's own are real runs)
    res = subprocess.run(
        [str(SWEEP)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=on_every_core,
        env={
            **os.environ,
            "PY": str(stub),
            "RUNS_DIR": str(runs),
            "LANE_STAGGER": "0.5",
            "SHIPPED": str(tmp_path / "shipped"),
            "PARKED": str(tmp_path / "parked"),
            **env,
        },
    )
    calls = [line.split(" ", 2) for line in log.read_text().splitlines()] if log.exists() else []
    return res, calls


def test_two_lanes_share_the_variants_each_on_its_own_cores(tmp_path):
    # lanes start 0.5 s apart (LANE_STAGGER): training 1.5 s, each then finds the other's run still held
    res, calls = sweep(tmp_path, train_seconds=1.5, LANES="2")
    if len(MACHINE_CORES) < 2:  # a one-core machine refuses two lanes, naming the problem
        assert res.returncode == 2 and "more than the 1 cores" in res.stderr
        return
    assert res.returncode == 0, res.stderr
    names = [c[0] for c in calls]
    assert sorted(names) == sorted(
        f"paper_{v}_n5_s5" for v in ("mad_gnn", "no_stability", "mlp_critic", "centralized_actor")
    )  # each once
    assert len({c[1] for c in calls}) == 2  # two disjoint core sets
    assert not any("--resume" in c[2] for c in calls)
    assert all("--total-env-steps 2000000" in c[2] and "--seeds 5" in c[2] for c in calls)


def test_a_run_held_by_another_process_is_skipped_and_a_rerun_resumes_what_has_checkpoints(tmp_path):
    from experiments.paper.runs import lock_path

    (tmp_path / "runs").mkdir()
    with open(lock_path(tmp_path / "runs", "no_stability"), "w") as held:  # the lock paper.status reads
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running sweep holds it
        res, calls = sweep(tmp_path, VARIANTS="mad_gnn no_stability")
    assert res.returncode == 0, res.stderr
    assert [c[0] for c in calls] == ["paper_mad_gnn_n5_s5"]
    assert "paper_no_stability_n5_s5: another process is training it; skipped" in res.stdout
    res, calls = sweep(tmp_path, VARIANTS="mad_gnn no_stability")  # the lock is free again
    assert res.returncode == 0, res.stderr
    assert [(c[0], "--resume" in c[2]) for c in calls[1:]] == [
        ("paper_mad_gnn_n5_s5", True),
        ("paper_no_stability_n5_s5", False),
    ]


def test_bad_lanes_are_refused(tmp_path):
    res, calls = sweep(tmp_path, LANES="two")
    assert res.returncode == 2 and "LANES must be a positive integer, got 'two'" in res.stderr and calls == []


def test_finished_runs_are_left_alone_and_no_lane_starts_without_a_run(tmp_path):
    """A run with a checkpoint at the sweep's budget is not started again; with one run left, one
    lane trains it on every core."""
    runs = tmp_path / "runs"
    for v, step in (("mad_gnn", 625), ("no_stability", 10)):  # 625 updates of 3,200 steps: 2M
        _fake_run(runs / f"paper_{v}_n5_s5", v, step)
    res, calls = sweep(tmp_path, LANES="2", VARIANTS="mad_gnn no_stability")
    assert res.returncode == 0, res.stderr
    assert "to train: no_stability (1 lane(s))" in res.stdout
    assert [(c[0], "--resume" in c[2]) for c in calls] == [("paper_no_stability_n5_s5", True)]
    every_core = subprocess.run(
        ["sh", "-c", "taskset -cp $$"], capture_output=True, text=True, preexec_fn=on_every_core
    ).stdout
    assert calls[0][1] == every_core.split(": ")[1].strip()  # not pinned: every core
    (runs / "paper_no_stability_n5_s5" / "checkpoints" / "625").mkdir()
    res, again = sweep(tmp_path, LANES="2", VARIANTS="mad_gnn no_stability")
    assert res.returncode == 0 and again == calls and "every paper run" in res.stdout


def _fake_run(run_dir, variant, step, rows=0):
    """A run directory as the bookkeeping sees it: config, ``rows`` metric lines, checkpoint ``step``."""
    from mad_gnn import checkpoint as ckpt
    from mad_gnn.config import TrainConfig

    ckpt.write_config(run_dir, TrainConfig(variant=variant, num_agents=5, num_seeds=5))
    (run_dir / "checkpoints" / str(step)).mkdir(parents=True)
    (run_dir / "checkpoints" / str(step) / "state").write_text(f"{variant} at {step}")
    (run_dir / "metrics.jsonl").write_text("".join(f'{{"update": {u}, "seed": 0}}\n' for u in range(1, rows + 1)))


def _real_run(run_dir, variant, step, rows=0):
    """A run directory that a copy verifies: the shipped run of ``variant`` (config, checkpoint),
    its checkpoint renumbered ``step``, and ``rows`` metric lines."""
    shipped = ROOT / "experiments" / "checkpoints" / f"{variant}_n5"
    (run_dir / "checkpoints").mkdir(parents=True)
    shutil.copy2(shipped / "config.json", run_dir / "config.json")
    shutil.copytree(shipped / "checkpoints" / "625", run_dir / "checkpoints" / str(step))
    (run_dir / "metrics.jsonl").write_text("".join(f'{{"update": {u}, "seed": 0}}\n' for u in range(1, rows + 1)))


def test_a_variant_shipped_at_its_budget_is_not_trained_again_unless_asked(tmp_path):
    """On a fresh clone (no runs) a variant whose finished run is shipped is done; RETRAIN=1 trains it."""
    _fake_run(tmp_path / "shipped" / "mad_gnn_n5", "mad_gnn", 625)
    _fake_run(tmp_path / "shipped" / "no_stability_n5", "no_stability", 300)  # shipped part-way: not done
    res, calls = sweep(tmp_path, VARIANTS="mad_gnn no_stability")
    assert res.returncode == 0, res.stderr
    assert [c[0] for c in calls] == ["paper_no_stability_n5_s5"]
    assert "mad_gnn: finished and shipped as" in res.stderr
    res, calls = sweep(tmp_path, VARIANTS="mad_gnn", RETRAIN="1")
    assert res.returncode == 0, res.stderr
    assert [(c[0], "--resume" in c[2]) for c in calls[1:]] == [("paper_mad_gnn_n5_s5", False)]


def test_parked_runs_are_put_back_and_resumed_and_never_overwrite_a_newer_run(tmp_path):
    """A parked run (``make paper-park``, committed) outlives the machine: the sweep puts it back into
    an empty runs directory and resumes it. Where the runs directory is ahead, it stays as it is;
    where it is behind, the parked copy replaces it."""
    from experiments.paper import runs as paper

    runs, parked = tmp_path / "runs", tmp_path / "parked"
    _real_run(runs / "paper_mad_gnn_n5_s5", "mad_gnn", 40, rows=42)  # 2 rows past its checkpoint
    _real_run(runs / "paper_no_stability_n5_s5", "no_stability", 30)
    assert paper.park(runs, parked=parked, log=lambda _: None) == [
        parked / "paper_mad_gnn_n5_s5",
        parked / "paper_no_stability_n5_s5",
    ]
    assert paper.park(runs, parked=parked, log=lambda _: None) == []  # nothing newer to park
    assert (parked / "paper_mad_gnn_n5_s5" / "metrics.jsonl").read_text().count("\n") == 40
    manifest = "checkpoints/40/default/manifest.ocdbt"
    assert (parked / "paper_mad_gnn_n5_s5" / manifest).read_bytes() == (
        ROOT / "experiments" / "checkpoints" / "mad_gnn_n5" / "checkpoints" / "625" / "default" / "manifest.ocdbt"
    ).read_bytes()

    shutil.rmtree(runs / "paper_mad_gnn_n5_s5")  # the machine lost this run
    shutil.rmtree(runs / "paper_no_stability_n5_s5")
    _real_run(runs / "paper_no_stability_n5_s5", "no_stability", 35)  # and trained this one on, past the parked 30
    _real_run(parked / "paper_mlp_critic_n5_s5", "mlp_critic", 20)
    _real_run(runs / "paper_mlp_critic_n5_s5", "mlp_critic", 10)  # behind its parked copy
    res, calls = sweep(tmp_path, VARIANTS="mad_gnn no_stability mlp_critic")
    assert res.returncode == 0, res.stderr
    assert [(c[0], "--resume" in c[2]) for c in calls] == [
        ("paper_mad_gnn_n5_s5", True),
        ("paper_no_stability_n5_s5", True),
        ("paper_mlp_critic_n5_s5", True),
    ]
    assert paper.saved_steps(runs / "paper_mad_gnn_n5_s5") == [40]
    assert paper.saved_steps(runs / "paper_no_stability_n5_s5") == [35]
    assert paper.saved_steps(runs / "paper_mlp_critic_n5_s5") == [20]
    assert "put back the parked run at update 20" in res.stdout and "(it was at update 10)" in res.stdout


def test_a_parked_run_is_not_put_back_over_a_run_in_training(tmp_path):
    from experiments.paper import runs as paper

    runs, parked = tmp_path / "runs", tmp_path / "parked"
    _fake_run(parked / "paper_mad_gnn_n5_s5", "mad_gnn", 40)
    _fake_run(runs / "paper_mad_gnn_n5_s5", "mad_gnn", 35)
    with open(paper.lock_path(runs, "mad_gnn"), "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert paper.unpark(runs, parked=parked, log=lambda _: None) == []
    assert paper.saved_steps(runs / "paper_mad_gnn_n5_s5") == [35]


def test_a_lane_skips_a_run_another_lane_finished_after_the_sweep_started(tmp_path):
    """The lanes get the list of unfinished variants at the start; one finished since is not resumed."""
    _fake_run(tmp_path / "runs" / "paper_mad_gnn_n5_s5", "mad_gnn", 625)
    res, calls = sweep(tmp_path, SWEEP_LANE="1", VARIANTS="mad_gnn no_stability")  # a lane, as the top level starts it
    assert res.returncode == 0, res.stderr
    assert [c[0] for c in calls] == ["paper_no_stability_n5_s5"]
    assert "paper_mad_gnn_n5_s5: has its 2000000 env steps already; skipped" in res.stdout
