"""Damaged run directories: every command that reads one refuses it with one line that names the
run, the file or checkpoint and what is wrong (no traceback), tells a damaged file apart from a
model that does not match, and leaves every file as it was (sha256 before and after). A resume
whose latest checkpoint is damaged names the newest complete one, which ``--resume-from``
continues; a run killed inside a checkpoint's write resumes from the last complete one.

One tiny run (2 updates, a checkpoint after each) is trained once for the module, through
``mad_gnn.cli.train``: a process SIGKILLed inside its write of checkpoint 2, then resumed in this
one. The tests damage copies of it. The commands run in-process (``main(argv)``) except where a
real process is the point: the kill, and orbax's shutdown noise."""

import contextlib
import hashlib
import io
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pytest

from experiments.paper import robustness
from mad_gnn import checkpoint as ckpt
from mad_gnn.cli import copy_run, evaluate, extract_seed, train
from mad_gnn.cli import gif as gifs
from mad_gnn.run import load_run
from tests.tiny import tiny_command_line

ROOT = pathlib.Path(__file__).parents[1]
SHIPPED = ROOT / "experiments" / "checkpoints" / "mad_gnn_n5"
# N=2 without obstacles, 2 episodes per update, one gradient step, 2 updates of one seed. The policy is
# tests/tiny.py's SMALL_POLICY, a smaller one of the same class: what is tested is the run directory,
# and its trainer compiles in 23 s instead of the default policy's 31 s (docs/performance.md, "The
# test suite"); it is trained twice.
TINY = tiny_command_line(2)


def digest(run: pathlib.Path) -> dict:
    """Every path under ``run``: a file's sha256, or "dir"."""
    return {
        p.relative_to(run).as_posix(): "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run.rglob("*"))
    }


def call(main, argv, capsys) -> tuple[int, str, str]:
    """``main(argv)`` as the command line runs it: (exit status, stdout, stderr)."""
    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_error_line(err: str, *words: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err and "Event loop is closed" not in err, err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


# The training process, killed inside orbax's write of checkpoint 2: all of it is written into
# its temporary directory, whose rename into checkpoints/2 (the commit) never comes.
KILLED_IN_WRITE = textwrap.dedent("""
    import pathlib, sys, time
    from orbax.checkpoint._src.path import atomicity

    finalize = atomicity.AtomicRenameTemporaryPath.finalize

    async def pause_before_the_commit_of_2(self, *args, **kwargs):
        if self.get_final().name == "2":
            pathlib.Path(sys.argv[1]).write_text(str(self.get()))
            time.sleep(600)
        return await finalize(self, *args, **kwargs)

    atomicity.AtomicRenameTemporaryPath.finalize = pause_before_the_commit_of_2
    from mad_gnn.cli import train
    sys.exit(train.main(sys.argv[2:]))
""")


@pytest.fixture(scope="module")
def killed(tmp_path_factory) -> tuple[pathlib.Path, pathlib.Path]:
    """``python -m mad_gnn.cli.train`` of the tiny run, SIGKILLed inside its write of checkpoint 2:
    (the run directory, checkpoint 2's temporary directory)."""
    runs = tmp_path_factory.mktemp("killed")
    marker = runs / "writing"
    with open(runs / "stderr", "w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-c", KILLED_IN_WRITE, str(marker)] + TINY + ["--runs-dir", str(runs), "--name", "tiny"],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )
    try:
        deadline = time.monotonic() + 300
        while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        assert marker.exists(), (runs / "stderr").read_text()[-3000:] or "no write of checkpoint 2 in 300 s"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    return runs / "tiny", pathlib.Path(marker.read_text())


@pytest.fixture(scope="module")
def resumed(killed, tmp_path_factory) -> tuple[pathlib.Path, str]:
    """A copy of the killed run, resumed (``--resume``) in this process: (its directory, stdout)."""
    runs = tmp_path_factory.mktemp("runs")
    shutil.copytree(killed[0], runs / "tiny")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert train.main(TINY + ["--runs-dir", str(runs), "--name", "tiny", "--resume"]) == 0
    return runs / "tiny", out.getvalue()


@pytest.fixture(scope="module")
def tiny_run(resumed) -> pathlib.Path:
    """The tiny run: checkpoints 1 and 2, complete."""
    assert ckpt.all_steps(resumed[0]) == [1, 2]
    return resumed[0]


def copy(run: pathlib.Path, tmp_path: pathlib.Path, name: str = "copy") -> pathlib.Path:
    shutil.copytree(run, tmp_path / name)
    return tmp_path / name


def data_file(run: pathlib.Path, step: int) -> pathlib.Path:
    """The largest of a checkpoint's data files (where the arrays are)."""
    return max(
        (run / "checkpoints" / str(step) / "default" / "ocdbt.process_0" / "d").iterdir(),
        key=lambda p: p.stat().st_size,
    )


def cut(path: pathlib.Path, size: int) -> None:
    path.write_bytes(path.read_bytes()[:size])


def edit_config(run: pathlib.Path, change) -> None:
    saved = json.loads((run / "config.json").read_text())
    change(saved)
    (run / "config.json").write_text(json.dumps(saved, indent=2))


def evaluate_argv(run: pathlib.Path) -> list[str]:
    return ["--run", str(run), "--n", "2", "--episodes", "1", "--out", str(run.parent / "eval.json")]


# every way a config.json goes wrong: (damage, words of the message after "<run>/config.json")
CONFIG_DAMAGE = {
    "not_json": (lambda run: cut(run / "config.json", 100), " is not valid JSON ("),
    "empty": (lambda run: cut(run / "config.json", 0), " is not valid JSON (Expecting value: line 1 column 1)"),
    "field_missing": (lambda run: edit_config(run, lambda c: c.pop("num_envs")), " has no field 'num_envs'"),
    "env_field_missing": (lambda run: edit_config(run, lambda c: c["env"].pop("mass")), " has no field 'env.mass'"),
    "wrong_type": (
        lambda run: edit_config(run, lambda c: c.update(num_envs="2")),
        ": field 'num_envs' must be an int, got \"2\"",
    ),
    "wrong_element_type": (
        lambda run: edit_config(run, lambda c: c["policy"].update(actor_mlp=[64, "64"])),
        ": field 'policy.actor_mlp' must be a list of ints, got [64, \"64\"]",
    ),
    "unknown_field": (
        lambda run: edit_config(run, lambda c: c["policy"].update(hidden_size=8)),
        ": field 'policy.hidden_size' is unknown to this version of mad_gnn",
    ),
    "invalid_value": (
        lambda run: edit_config(run, lambda c: c.update(num_minibatches=3)),
        ": TrainConfig.num_minibatches must divide num_envs (2), got 3",
    ),
}


@pytest.mark.parametrize("damage", CONFIG_DAMAGE, ids=str)
def test_a_damaged_config_json_is_named_with_its_field(tiny_run, tmp_path, capsys, damage):
    run = copy(tiny_run, tmp_path)
    change, words = CONFIG_DAMAGE[damage]
    change(run)
    before = digest(run)
    rc, _, err = call(evaluate.main, evaluate_argv(run), capsys)
    assert rc == 2
    assert_one_error_line(err, f"error: {run}/config.json{words}")
    rc, _, err = call(train.main, TINY + ["--runs-dir", str(tmp_path), "--name", "copy", "--resume"], capsys)
    assert rc == 2
    assert_one_error_line(err, f"error: {run}/config.json{words}")
    assert digest(run) == before


def _metadata_without_tree(run):
    path = run / "checkpoints" / "2" / "default" / "_METADATA"
    saved = json.loads(path.read_text())
    path.write_text(json.dumps({"params": {}, "use_ocdbt": saved["use_ocdbt"]}))  # an older orbax's layout


def _other_model(run):
    edit_config(run, lambda c: c["policy"].update(gru_hidden=c["policy"]["gru_hidden"] // 2))


# every way a checkpoint goes wrong: (damage, words of the message; {run} and {file} filled in)
CHECKPOINT_DAMAGE = {
    "data_file_truncated": (
        lambda run: cut(data_file(run, 2), 100),
        "checkpoint 2 of {run} is damaged: data file {file} is truncated: 100 bytes, "
        "where the checkpoint reads up to byte ",
    ),
    "data_file_missing": (
        lambda run: data_file(run, 2).unlink(),
        "checkpoint 2 of {run} is damaged: data file {file} is missing",
    ),
    "metadata_not_json": (
        lambda run: cut(run / "checkpoints/2/default/_METADATA", 40),
        "checkpoint 2 of {run} is damaged: checkpoints/2/default/_METADATA is not valid JSON (",
    ),
    "manifest_missing": (
        lambda run: (run / "checkpoints/2/default/manifest.ocdbt").unlink(),
        "checkpoint 2 of {run} is damaged: checkpoints/2/default/manifest.ocdbt is missing",
    ),
    "older_orbax": (
        _metadata_without_tree,
        "checkpoint 2 of {run} was written by an incompatible version of orbax: "
        "checkpoints/2/default/_METADATA has no tree_metadata",
    ),
    "other_model": (
        _other_model,
        "checkpoint 2 of {run} does not match the model its config describes: parameter params/actor/direction/gru/",
    ),
    "no_checkpoints": (lambda run: shutil.rmtree(run / "checkpoints"), "no complete checkpoint in {run}/checkpoints"),
}


@pytest.mark.parametrize("damage", CHECKPOINT_DAMAGE, ids=str)
def test_a_damaged_checkpoint_is_told_apart_from_a_model_that_does_not_match(tiny_run, tmp_path, capsys, damage):
    run = copy(tiny_run, tmp_path)
    file = data_file(run, 2).relative_to(run).as_posix()
    change, words = CHECKPOINT_DAMAGE[damage]
    change(run)
    before = digest(run)
    rc, out, err = call(evaluate.main, evaluate_argv(run), capsys)
    assert rc == 2 and out == ""
    line = assert_one_error_line(err, words.format(run=run, file=file))
    assert (f"of {run} is damaged: " in line) == damage.startswith(("data_file", "metadata", "manifest"))
    assert digest(run) == before


@pytest.mark.parametrize("command", ["extract_seed", "gifs", "robustness", "copy_run"])
def test_every_command_that_reads_a_run_names_the_damaged_file(tiny_run, tmp_path, capsys, command):
    run = copy(tiny_run, tmp_path)
    file = data_file(run, 2)
    cut(file, 100)
    before = digest(run)
    main, argv = {
        "extract_seed": (extract_seed.main, ["--run", str(run), "--out", str(tmp_path / "seed0")]),
        "gifs": (gifs.main, ["--run", str(run), "--n", "2", "--out", str(tmp_path / "gifs")]),
        "robustness": (robustness.main, ["--run", str(run), "--ns", "2", "--out", str(tmp_path / "out")]),
        "copy_run": (copy_run.main, [str(run), str(tmp_path / "seed0"), "--update", "2"]),
    }[command]
    rc, _, err = call(main, argv, capsys)
    assert rc == 2
    assert_one_error_line(
        err, f"checkpoint 2 of {run} is damaged: data file {file.relative_to(run).as_posix()} is truncated"
    )
    assert digest(run) == before and not (tmp_path / "seed0").exists()


def test_a_damaged_metrics_line_is_named_and_a_line_cut_short_by_a_kill_is_not(tiny_run, tmp_path, capsys):
    run = copy(tiny_run, tmp_path)
    lines = (run / "metrics.jsonl").read_text().splitlines(keepends=True)
    (run / "metrics.jsonl").write_text("".join(lines) + lines[-1][:30])  # an append cut short: no newline
    assert [r["update"] for r in ckpt.read_metrics(run)] == [1, 2]
    (run / "metrics.jsonl").write_text(lines[0] + lines[1][:30] + "\n" + "".join(lines[2:]))
    before = digest(run)
    rc, _, err = call(extract_seed.main, ["--run", str(run), "--out", str(tmp_path / "seed0")], capsys)
    assert rc == 2
    assert_one_error_line(err, f"error: {run}/metrics.jsonl line 2 is not valid JSON (")
    assert digest(run) == before and not (tmp_path / "seed0").exists()


def test_a_resume_refuses_a_damaged_latest_checkpoint_and_resume_from_continues_from_the_complete_one(
    tiny_run, tmp_path, capsys
):
    run = copy(tiny_run, tmp_path)
    damaged = data_file(run, 2)
    cut(damaged, 100)
    before = digest(run)
    resume = TINY + ["--runs-dir", str(tmp_path), "--name", "copy"]
    rc, _, err = call(train.main, resume + ["--resume"], capsys)
    assert rc == 2
    assert_one_error_line(
        err,
        f"error: checkpoint 2 of {run} is damaged: data file {damaged.relative_to(run).as_posix()} is truncated",
        "the newest complete checkpoint is 1: resume from it with --resume-from 1",
        "nothing in the run directory was changed",
    )
    rc, _, err = call(train.main, resume + ["--resume-from", "7"], capsys)
    assert rc == 2
    assert_one_error_line(err, f"error: {run} has no complete checkpoint 7 to resume from (complete: 1, 2)")
    rc, _, err = call(train.main, resume + ["--resume-from", "2"], capsys)
    assert rc == 2
    assert_one_error_line(err, f"error: checkpoint 2 of {run} is damaged", "newest complete checkpoint is 1")
    assert digest(run) == before

    rc, out, err = call(train.main, resume + ["--resume-from", "1"], capsys)
    assert rc == 0, err
    assert f"resumed {run} from update 1" in out and "moved checkpoint(s) 2, past update 1" in out
    # the damaged checkpoint and the metrics as they were are kept, byte for byte, under superseded/
    (aside,) = (run / "superseded").iterdir()
    assert aside.name.startswith("resume_from_1_")
    kept = digest(aside)
    assert kept["metrics.jsonl"] == before["metrics.jsonl"]
    assert {k: v for k, v in kept.items() if k.startswith("checkpoints/2")} == {
        k: v for k, v in before.items() if k.startswith("checkpoints/2")
    }
    assert {k: v for k, v in digest(run).items() if k.startswith("checkpoints/1")} == {
        k: v for k, v in before.items() if k.startswith("checkpoints/1")
    }
    # update 2 trained again from checkpoint 1 is the run's own update 2, bit for bit
    _, state, step = load_run(run)
    _, want, _ = load_run(tiny_run)
    assert step == 2
    jax.tree.map(np.testing.assert_array_equal, state, want)
    assert [(r["update"], r["seed"]) for r in ckpt.read_metrics(run)] == [(1, 0), (2, 0)]


def test_a_run_killed_inside_a_checkpoint_write_resumes_from_the_last_complete_one(killed, resumed):
    """The killed process had written all of checkpoint 2 but its commit: orbax sees 1 alone, the
    resume continues from 1 (dropping the metrics line the killed process logged for update 2),
    writes 2 anew in place of the temporary directory, and lands on the state the killed process
    was writing, bit for bit."""
    import orbax.checkpoint as ocp

    from mad_gnn.run import _state_shapes

    run, tmp = killed
    assert tmp.parent == run / "checkpoints" and tmp.name.startswith("2.") and (tmp / "default" / "_METADATA").exists()
    assert ckpt.all_steps(run) == [1] and ckpt.latest_step(run) == 1
    logged = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["update"] for r in logged] == [1, 2]
    config = ckpt.read_config(run, complete=True)
    with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as checkpointer:  # what the killed process wrote
        written = checkpointer.restore(tmp / "default", args=ocp.args.StandardRestore(_state_shapes(config)))

    again, out = resumed
    assert f"resumed {again} from update 1" in out
    assert ckpt.all_steps(again) == [1, 2] and not any(
        p.name.startswith("2.") for p in (again / "checkpoints").iterdir()
    )
    _, state, _ = load_run(again)
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, written), state)
    rows = ckpt.read_metrics(again)
    strip = lambda r: {k: v for k, v in r.items() if k != "wall_time"}  # noqa: E731
    assert [strip(r) for r in rows] == [strip(r) for r in logged]


def test_the_command_line_prints_one_line_and_no_shutdown_noise(tmp_path):
    """``python -m mad_gnn.cli.evaluate`` on a shipped policy whose largest data file is cut to 100
    bytes: before, orbax's failed read left reads in flight that hit its closed event loop
    ("RuntimeError: Event loop is closed", printed as tracebacks at exit)."""
    run = tmp_path / SHIPPED.name
    shutil.copytree(SHIPPED, run)
    file = data_file(run, 625)
    cut(file, 100)
    before = digest(run)
    done = subprocess.run(
        [sys.executable, "-m", "mad_gnn.cli.evaluate", "--run", str(run), "--n", "5", "--episodes", "2"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == (
        f"error: checkpoint 625 of {run} is damaged: data file {file.relative_to(run).as_posix()} "
        "is truncated: 100 bytes, where the checkpoint reads up to byte 622527\n"
    )
    assert digest(run) == before


def test_copy_run_copies_what_a_resume_needs_and_never_loses_anything(tiny_run, tmp_path, capsys):
    """``mad-gnn copy-run``: the copy loads as the run does at the update copied, with the metrics up
    to it; a damaged latest checkpoint is passed over for the newest complete one (the source
    untouched); and a destination that is ahead, holds another run or is not a run is left as it was."""
    from mad_gnn.run import copy_run as copy_fn

    run = copy(tiny_run, tmp_path, "src")
    before = digest(run)
    assert copy_fn(run, tmp_path / "dest") == 2
    config, state, step = load_run(tmp_path / "dest")
    want = load_run(run)
    assert step == 2 and config == want[0]
    jax.tree.map(np.testing.assert_array_equal, state, want[1])
    assert [r["update"] for r in ckpt.read_metrics(tmp_path / "dest")] == [r["update"] for r in ckpt.read_metrics(run)]
    assert digest(run) == before

    # the destination at or past the update: left alone
    dest = digest(tmp_path / "dest")
    rc, out, _ = call(copy_run.main, [str(run), str(tmp_path / "dest"), "--update", "1"], capsys)
    assert rc == 0 and "left as it is" in out and digest(tmp_path / "dest") == dest

    # an older copy of the same run is brought forward
    assert copy_fn(run, tmp_path / "old", update=1) == 1
    assert [r["update"] for r in ckpt.read_metrics(tmp_path / "old")] == [1]
    assert copy_fn(run, tmp_path / "old") == 2 and ckpt.all_steps(tmp_path / "old") == [2]

    # another run, or a folder that is not a run: refused by name, unchanged
    other = copy(tiny_run, tmp_path, "other")
    edit_config(other, lambda c: c.update(lr=1.0))
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep me")
    for dest, words in ((other, "holds another run"), (tmp_path / "notes", "is not a run directory")):
        kept = digest(dest)
        rc, _, err = call(copy_run.main, [str(run), str(dest)], capsys)
        assert rc == 2
        assert_one_error_line(err, str(dest), words)
        assert digest(dest) == kept

    # a damaged latest checkpoint: the newest complete one is copied
    cut(data_file(run, 2), 100)
    assert copy_fn(run, tmp_path / "from_damaged") == 1
    assert ckpt.all_steps(tmp_path / "from_damaged") == [1]
