"""Every command serves every system: ``train``, ``evaluate`` (the policy and ``--controller``),
``gif`` and ``extract-seed`` through the command line on navigation, on the power grid and on the
tutorial's ring, a system defined in a file outside ``envs/`` (``--system
docs/examples/ring.py:Ring``), and ``evaluate --controller base`` on navigation's shipped policy;
the run directory records the system, so every command loads it again.

The runs are tiny (2 updates of one seed, the mechanics tests' smaller policy): what is tested is the
commands, not learning."""

import json
import pathlib

import jax
import numpy as np
import pytest

from mad_gnn.cli import evaluate, extract_seed, gif, train
from mad_gnn.config import TrainConfig
from mad_gnn.evaluate import make_rollout
from tests.test_damaged_runs import assert_one_error_line, call
from tests.tiny import policy_flags

ROOT = pathlib.Path(__file__).resolve().parents[1]
RING = "docs/examples/ring.py:Ring"
SHIPPED_NAV = ROOT / "experiments" / "checkpoints" / "mad_gnn_n5"
COMMON = [
    "--num-envs",
    "2",
    "--num-minibatches",
    "1",
    "--update-epochs",
    "1",
    "--checkpoint-every",
    "1",
    "--no-progress",
    *policy_flags(),
]
SYSTEMS = {
    "ring": (["--system", RING, "--n", "3", "--total-env-steps", str(2 * 40 * 2)], "ring_mad_gnn_n3_s1", ()),
    "power_grid": (
        ["--system", "power_grid", "--n", "4", "--total-env-steps", str(2 * 50 * 2)],
        "power_grid_mad_gnn_n4_s1",
        ("max_freq_dev_hz",),
    ),
    "navigation": (
        ["--system", "navigation", "--n", "2", "--env.num-obstacles", "0", "--total-env-steps", str(2 * 25 * 2)],
        "mad_gnn_n2_s1",
        ("goal_reach_rate", "collisions_per_agent"),
    ),
}
PREFIX = {"ring": "ring_", "power_grid": "power_grid_", "navigation": ""}
EVERY_SYSTEM = (
    "return_mean",
    "return_std_episodes",
    "return_std_seeds",
    "return_per_agent",
    "converged",
    "error_ratio_mean",
    "error_ratio_max",
    "settling_steps",
)


@pytest.fixture(scope="module", params=sorted(SYSTEMS))
def trained(request, tmp_path_factory):
    """A run trained through ``mad-gnn train`` for each system, in a directory and working directory
    of its own (the ring's file is named relative to the repository's root)."""
    flags, name, _ = SYSTEMS[request.param]
    runs = tmp_path_factory.mktemp(f"runs_{request.param}")
    mp = pytest.MonkeyPatch()
    mp.chdir(ROOT)
    try:
        assert train.main([*flags, *COMMON, "--runs-dir", str(runs)]) in (0, None)
    finally:
        mp.undo()
    return request.param, runs / name


def test_the_run_records_its_system(trained):
    system, run = trained
    recorded = json.loads((run / "config.json").read_text())["system"]
    if system == "ring":  # a file is recorded with its absolute path: the run loads from anywhere
        assert recorded == f"{ROOT / 'docs' / 'examples' / 'ring.py'}:Ring"
    else:
        assert recorded == system
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["update"] for r in rows] == [1, 2]
    assert (run / "learning_curve.png").stat().st_size > 0


def test_evaluate_reports_what_every_system_has_and_its_own_metrics(trained, tmp_path, capsys, monkeypatch):
    system, run = trained
    monkeypatch.chdir(tmp_path)  # the run, not the working directory, says what the system is
    rc, out, _ = call(evaluate.main, ["--run", str(run), "--n", "2", "3", "--episodes", "3"], capsys)
    assert rc == 0, out
    result = json.loads((run / "eval.json").read_text())
    own = SYSTEMS[system][2]
    for row in result["rows"]:
        for key in (*EVERY_SYSTEM, *own):
            assert np.isfinite(row[key]), (key, row)
        assert 0.0 <= row["converged"] <= 1.0
        assert row["error_ratio_max"] >= row["error_ratio_mean"] >= 0.0
    assert "converged" in out and all(k.replace("_", " ") in out for k in own)


def test_the_base_controller_alone_runs_the_policys_episodes(trained, tmp_path, capsys):
    system, run = trained
    rc, out, _ = call(evaluate.main, ["--run", str(run), "--n", "3", "--episodes", "3", "--controller", "base"], capsys)
    assert rc == 0, out
    base = json.loads((run / "eval_base.json").read_text())
    assert base["controller"] == "base" and set(EVERY_SYSTEM) <= set(base["rows"][0])
    # the same key, the same episode: the policy and the base controller start from the same state
    from mad_gnn.run import load_run

    config, state, _ = load_run(run)
    key = jax.random.PRNGKey(7)
    ours = make_rollout(config, 3, record_states=True)(jax.tree.map(lambda x: x[0], state.params), key, 3)
    alone = make_rollout(config, 3, record_states=True, controller="base")(np.zeros(()), key, 3)
    jax.tree.map(np.testing.assert_array_equal, ours["initial_state"], alone["initial_state"])
    # and the base controller alone acts u = u_base: its first action is the reset state's base action
    s0 = alone["initial_state"]
    u_base = config.network_system.base_controller(s0, config.network_system.with_max_agents(config.env, 3))
    step = config.network_system.step
    env = config.network_system.with_max_agents(config.env, 3)
    k_steps = jax.random.split(key)[1]
    k_env = jax.random.split(jax.random.split(k_steps, env.episode_length)[0])[1]
    s1 = step(k_env, s0, u_base, env)[1]
    # to float32 rounding: the rollout is one compiled scan, this step runs op by op
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    jax.tree.map(close, jax.tree.map(lambda x: x[0], alone["states"]), s1)


def test_gif_and_extract_seed(trained, tmp_path, capsys):
    system, run = trained
    rc, out, _ = call(gif.main, ["--run", str(run), "--n", "3", "--steps", "4", "--out", str(tmp_path)], capsys)
    assert rc == 0, out
    drawn = sorted(p.name for p in tmp_path.iterdir())
    stem = f"episode_{PREFIX[system]}mad_gnn_n3"
    assert f"{stem}.gif" in drawn and all((tmp_path / p).stat().st_size > 0 for p in drawn)
    rc, out, _ = call(extract_seed.main, ["--run", str(run), "--seed", "0", "--out", str(tmp_path / "one")], capsys)
    assert rc == 0, out
    assert (
        TrainConfig.from_dict(json.loads((tmp_path / "one" / "config.json").read_text())).system
        == json.loads((run / "config.json").read_text())["system"]
    )


def test_navigation_and_the_grid_reference_controllers_through_evaluate(capsys, tmp_path):
    rc, out, _ = call(
        evaluate.main,
        [
            "--run",
            str(SHIPPED_NAV),
            "--n",
            "3",
            "--episodes",
            "2",
            "--controller",
            "base",
            "--out",
            str(tmp_path / "nav_base.json"),
        ],
        capsys,
    )
    assert rc == 0, out
    row = json.loads((tmp_path / "nav_base.json").read_text())["rows"][0]
    assert {"goal_reach_rate", "collisions_per_agent", *EVERY_SYSTEM} <= set(row)


def test_an_unknown_controller_or_system_is_one_line(trained, capsys, tmp_path):
    _, run = trained
    rc, _, err = call(evaluate.main, ["--run", str(run), "--n", "3", "--controller", "nope"], capsys)
    assert rc == 2
    assert_one_error_line(err, "no reference controller 'nope'", "base")
    rc, _, err = call(train.main, ["--system", "no_such_module_here:Thing", "--runs-dir", str(tmp_path)], capsys)
    assert rc == 2
    assert_one_error_line(err, "cannot import module 'no_such_module_here'")
    rc, _, err = call(
        train.main, ["--system", str(tmp_path / "missing.py") + ":Thing", "--runs-dir", str(tmp_path)], capsys
    )
    assert rc == 2
    assert_one_error_line(err, "missing.py", "does not exist")
