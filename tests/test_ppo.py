"""PPO: the pieces of the learning path, determinism, checkpoints and resume, sweeps over seeds and
N. The tests share one compiled program (tests/tiny.py), so they live in one module (one xdist worker)."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.navigation import EnvParams
from mad_gnn import checkpoint as ckpt
from mad_gnn.config import TrainConfig
from mad_gnn.loss import gae
from mad_gnn.ppo import make_trainer
from tests.sharding_check import summary
from tests.tiny import RATIO_ROUNDING, SIZES, TINY, run_sweep, tiny, tiny_programs, train_tiny

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sweep():
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    return keys, run_sweep(keys)


def test_gae_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    T, B, A = 25, 3, 4
    r, v = rng.normal(size=(T, B)), rng.normal(size=(T, B, A))
    adv, ret = gae(jnp.asarray(r), jnp.asarray(v), 0.99, 0.95)
    want = np.zeros((T, B, A))
    acc = np.zeros((B, A))
    for t in reversed(range(T)):
        nv = v[t + 1] if t + 1 < T else 0.0  # the episode end is terminal
        acc = r[t][:, None] + 0.99 * nv - v[t] + 0.99 * 0.95 * acc
        want[t] = acc
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-5)
    # per-agent rewards (shared_reward=False): the same recursion, column by column
    ra = rng.normal(size=(T, B, A))
    adv_a, _ = gae(jnp.asarray(ra), jnp.asarray(v), 0.99, 0.95)
    for a in range(A):
        adv_1, _ = gae(jnp.asarray(ra[..., a]), jnp.asarray(v[..., a : a + 1]), 0.99, 0.95)
        np.testing.assert_allclose(adv_a[..., a], adv_1[..., 0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ret, want + v, rtol=1e-5, atol=1e-5)


def test_first_ratios_are_one_and_nothing_is_nan(sweep):
    _, (state, metrics) = sweep
    # The first minibatch of the first epoch runs at the behaviour parameters: ratios are 1 up to
    # float32 rounding. The rollout evaluates one step at a time and the update all steps at once,
    # so XLA rounds M differently (relative ~1e-6 after the GNN, LRU and SSM); D = D_old M_old / M_new
    # carries that into atanh, whose slope is <= 1/(2 c) = 500 at the direction clip c = 1e-3, in
    # each of 2 components: |ratio - 1| <= 1e-3. Seen: 5e-6 to 1e-4 at saturated directions.
    assert np.all(np.asarray(metrics["ratio_dev_first"]) < RATIO_ROUNDING)
    assert not np.any(np.asarray(metrics["nonfinite"]))
    for leaf in jax.tree.leaves(state.params):
        assert np.all(np.isfinite(np.asarray(leaf)))
    for k, v in metrics.items():
        assert np.all(np.isfinite(np.asarray(v, np.float64))), k


def test_one_program_serves_every_seed_and_team_size_and_seeds_do_not_interact(sweep):
    keys, (state, metrics) = sweep
    _, _, segment = tiny_programs(TINY)
    np.testing.assert_array_equal(state.num_agents, SIZES)
    assert metrics["episode_return"].shape == (4, 2)
    # the same seed gives the same result; reordering the seeds reorders the results (nothing
    # leaks between the vmapped runs); other seeds give other results
    perm = np.array([2, 0, 3, 1])
    # counted around the call, not as 1: the one-seed test traces these jits at another batch size
    compiled = segment(2)._cache_size(), tiny_programs(TINY)[1]._cache_size()
    state2, metrics2 = run_sweep(keys[perm], SIZES[perm])
    assert (segment(2)._cache_size(), tiny_programs(TINY)[1]._cache_size()) == compiled  # nothing recompiled
    np.testing.assert_allclose(
        metrics2["episode_return"], np.asarray(metrics["episode_return"])[perm], rtol=1e-5, atol=1e-4
    )
    p, p2 = jax.tree.leaves(state.params)[0], jax.tree.leaves(state2.params)[0]
    np.testing.assert_allclose(p2, np.asarray(p)[perm], rtol=1e-5, atol=1e-5)
    _, metrics3 = run_sweep(keys, SIZES)
    np.testing.assert_array_equal(metrics3["episode_return"], metrics["episode_return"])
    assert not np.allclose(np.asarray(p)[1], np.asarray(p)[3])  # seeds 1 and 3 share N = 2


def test_one_seed_runs_unbatched_and_matches_its_seed_in_a_sweep(sweep):
    """``programs(...).segment`` runs a single seed without vmap (faster on XLA:CPU); it computes
    the same update as that seed inside the 4-seed sweep, to float32 rounding (the batched and
    unbatched programs may sum in another order, and the one-seed program is compiled at
    conftest's level 0, the sweep at RUN_LONG: returns to 1e-4 relative, parameters far below one
    Adam step of lr)."""
    keys, (state, metrics) = sweep
    state1, metrics1 = run_sweep(keys[:1], SIZES[:1])
    np.testing.assert_allclose(
        metrics1["episode_return"], np.asarray(metrics["episode_return"])[:1], rtol=1e-4, atol=1e-4
    )
    for a, b in zip(jax.tree.leaves(state1.params), jax.tree.leaves(state.params)):
        assert a.shape == (1,) + b.shape[1:]
        assert np.abs(np.asarray(a)[0] - np.asarray(b)[0]).max() < 0.05 * TINY.lr


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """4 updates of the 4 seeds of TINY, checkpointed every 2: ``(config, run_dir, state, rows)``."""
    config = tiny(total_env_steps=8 * 25 * 4)
    run_dir = tmp_path_factory.mktemp("full") / "full"
    state, rows = train_tiny(config, run_dir, num_agents=SIZES)
    return config, run_dir, state, rows


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]


def test_checkpoint_resume_is_bit_identical(full_run, tmp_path):
    config, full_dir, full_state, full_rows = full_run
    # a run "killed" after its first checkpoint, then resumed
    train_tiny(config, tmp_path / "killed", stop_after_updates=2, num_agents=SIZES)
    assert ckpt.latest_step(tmp_path / "killed") == 2
    with open(tmp_path / "killed" / "metrics.jsonl", "a") as f:  # a half-finished segment's log line
        f.write(json.dumps({"update": 3, "seed": 0}) + "\n")
    resumed_state, resumed_rows = train_tiny(config, tmp_path / "killed", resume=True, num_agents=SIZES)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(full_state), jax.device_get(resumed_state))
    assert _strip(resumed_rows) == _strip(full_rows)
    assert _strip(ckpt.read_metrics(tmp_path / "killed")) == _strip(full_rows)
    # the resumed process's clock counts on from the killed one's: wall time never runs backwards in
    # the file itself (read raw: ckpt.read_metrics would repair a log that restarted its clock)
    walls = [json.loads(line)["wall_time"] for line in (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()]
    assert walls == sorted(walls) and walls[-1] > walls[len(walls) // 2 - 1] > 0
    assert (full_dir / "learning_curve.png").stat().st_size > 1000
    assert json.loads((full_dir / "config.json").read_text())["num_envs"] == 8


def test_a_shorter_last_segment_runs_in_the_same_compiled_program(full_run, tmp_path):
    """A budget that is not a multiple of ``checkpoint_every`` (3 updates in segments of 2) runs its
    last segment of 1 update in the program of 2 (``active`` is data), so nothing compiles again,
    and its updates are the first 3 of the 4-update run."""
    config, _, _, full_rows = full_run
    segment = tiny_programs(TINY)[2]
    before = segment.cache_info().currsize, segment(2)._cache_size()
    state, rows = train_tiny(config.replace(total_env_steps=8 * 25 * 3), tmp_path / "ragged", num_agents=SIZES)
    assert (segment.cache_info().currsize, segment(2)._cache_size()) == before
    assert ckpt.latest_step(tmp_path / "ragged") == 3 and int(np.asarray(state.update).max()) == 3
    assert _strip(rows) == _strip(full_rows)[: 3 * 4]  # 3 updates x 4 seeds, bit for bit
    assert [r["update"] for r in ckpt.read_metrics(tmp_path / "ragged")] == [u for u in (1, 2, 3) for _ in range(4)]


def test_a_parked_run_put_back_on_a_new_machine_resumes_bit_identically(full_run, tmp_path):
    """``experiments.paper.runs park`` / ``unpark``: a run under way, kept in the repository and put back
    into an empty runs directory (a machine laid anew), resumes to the state and the metrics of
    the run that was never interrupted."""
    from experiments.paper import runs as paper

    config, _, full_state, full_rows = full_run
    runs, parked, fresh = tmp_path / "runs", tmp_path / "parked", tmp_path / "fresh"
    run = runs / paper.run_name(config.variant)
    train_tiny(config, run, stop_after_updates=2, num_agents=SIZES)
    with open(run / "metrics.jsonl", "a") as f:  # a half-finished segment's log line, past the checkpoint
        f.write(json.dumps({"update": 3, "seed": 0}) + "\n")
    assert paper.park(runs, parked=parked, log=lambda _: None) == [parked / run.name]
    assert paper.saved_steps(parked / run.name) == [2]
    assert max(json.loads(line)["update"] for line in (parked / run.name / "metrics.jsonl").open()) == 2
    assert paper.unpark(fresh, parked=parked, log=lambda _: None) == [fresh / run.name]
    state, rows = train_tiny(config, fresh / run.name, resume=True, num_agents=SIZES)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(full_state), jax.device_get(state))
    assert _strip(rows) == _strip(full_rows)
    # the resumed run is now ahead of its parked copy: putting back again changes nothing
    assert paper.unpark(fresh, parked=parked, log=lambda _: None) == []
    assert paper.saved_steps(fresh / run.name)[-1] == 4


def test_wall_time_of_logs_that_restarted_the_clock_at_each_resume_is_made_cumulative():
    rows = [
        {"update": u, "seed": s, "wall_time": w}
        for u, w in [(1, 10.0), (2, 20.0), (3, 5.0), (4, 9.0), (5, 2.0)]
        for s in range(2)
    ]
    assert [r["wall_time"] for r in ckpt.cumulative_wall_time(rows)][::2] == [10.0, 20.0, 25.0, 29.0, 31.0]
    assert ckpt.cumulative_wall_time(ckpt.cumulative_wall_time(rows)) == ckpt.cumulative_wall_time(rows)


def test_one_seed_of_a_run_extracted_resumes_onto_that_seeds_own_stream(full_run, tmp_path):
    """Seed 1 of the 4, at update 2, as a run of its own (how the shipped policies are made):
    resumed to update 4 by the one-seed program, it lands where seed 1 of the full sweep did, to
    the batched-vs-unbatched rounding of test_one_seed_runs_unbatched_and_matches_its_seed_in_a_sweep:
    its key, optimiser state and value normaliser came along. Bad requests write nothing."""
    from mad_gnn.run import extract_seed, load_run

    config, full_dir, full_state, full_rows = full_run
    one = extract_seed(full_dir, 1, tmp_path / "seed1", step=2)
    saved = ckpt.read_config(one)
    assert saved == config.replace(num_seeds=1, num_agents=int(SIZES[1]), keep_checkpoints=1)
    assert _strip(ckpt.read_metrics(one)) == [
        {**r, "seed": 0} for r in _strip(full_rows) if r["seed"] == 1 and r["update"] <= 2
    ]
    with pytest.raises(ckpt.CheckpointError, match="exists already"):
        extract_seed(full_dir, 0, one)
    with pytest.raises(ValueError, match=r"seed must be in \[0, 4\)"):
        extract_seed(full_dir, 4, tmp_path / "seed4")
    assert not (tmp_path / "seed4").exists()
    state1, rows1 = train_tiny(saved, one, resume=True)
    assert load_run(one)[2] == 4 and [r["update"] for r in rows1] == [1, 2, 3, 4]
    np.testing.assert_allclose(
        [r["episode_return"] for r in rows1[2:]],
        [r["episode_return"] for r in full_rows if r["seed"] == 1][2:],
        rtol=1e-4,
        atol=1e-4,
    )
    for a, b in zip(jax.tree.leaves(jax.device_get(state1.params)), jax.tree.leaves(jax.device_get(full_state.params))):
        assert np.abs(np.asarray(a)[0] - np.asarray(b)[1]).max() < 0.05 * TINY.lr


def test_paper_ship_replaces_a_shipped_checkpoint_by_seed_0_of_a_finished_run_only(full_run, tmp_path):
    """``experiments.paper.ship``: a finished paper run's seed 0 replaces the shipped folder; an
    unfinished one is left alone (the shipped folder untouched) unless ``partial``."""
    from experiments.paper import runs as paper

    config, full_dir, _, _ = full_run
    runs, shipped = tmp_path / "runs", tmp_path / "shipped"
    shutil.copytree(full_dir, runs / "paper_mad_gnn_n5_s5")
    shutil.copytree(full_dir, runs / "paper_mlp_critic_n5_s5")  # a mad_gnn run under another name: only copied
    shutil.rmtree(runs / "paper_mlp_critic_n5_s5" / "checkpoints" / "4")  # at update 2 of 4
    (shipped / "mad_gnn_n5").mkdir(parents=True)
    (shipped / "mad_gnn_n5" / "old").write_text("the policy shipped before")
    (shipped / "mlp_critic_n5").mkdir()
    (shipped / "mlp_critic_n5" / "old").write_text("the policy shipped before")
    said = []
    done = paper.ship(runs, ["mad_gnn", "mlp_critic", "no_stability"], shipped=shipped, log=said.append)
    assert done == [shipped / "mad_gnn_n5"] and sorted(p.name for p in shipped.iterdir()) == [
        "mad_gnn_n5",
        "mlp_critic_n5",
    ]
    assert not (shipped / "mad_gnn_n5" / "old").exists() and (shipped / "mlp_critic_n5" / "old").exists()
    assert ckpt.read_config(shipped / "mad_gnn_n5") == config.replace(
        num_seeds=1, num_agents=int(SIZES[0]), keep_checkpoints=1
    )
    assert ckpt.latest_step(shipped / "mad_gnn_n5") == 4
    assert any("update 2 of 4; not shipped" in s for s in said) and any(
        "no_stability: no checkpoint" in s for s in said
    )
    assert paper.ship(runs, ["mlp_critic"], shipped=shipped, partial=True, log=said.append) == [
        shipped / "mlp_critic_n5"
    ]
    assert ckpt.latest_step(shipped / "mlp_critic_n5") == 2 and not (shipped / "mlp_critic_n5" / "old").exists()


def test_a_seed_that_turns_nonfinite_stops_the_run_before_its_state_is_saved(tmp_path):
    """A seed whose parameters become NaN stops the run after that segment: its metrics are logged,
    the state is not checkpointed, so the last checkpoint is the last finite one (rotation would
    otherwise delete every good one); the other seeds stay finite (vmapped seeds do not interact).
    ``on_nonfinite="continue"`` warns and goes on."""
    from mad_gnn.run import NonFiniteError

    config = TINY.replace(total_env_steps=8 * 25 * 4)
    train_tiny(config, tmp_path / "run", stop_after_updates=2, num_agents=SIZES)
    _, init, _ = tiny_programs(config)
    _, state = ckpt.restore(tmp_path / "run", init(jax.random.split(jax.random.PRNGKey(0), 4), SIZES))
    log_std = state.params["actor"]["direction"]["log_std"]
    state.params["actor"]["direction"]["log_std"] = log_std.at[1].set(jnp.nan)  # seed 1 only
    shutil.rmtree(tmp_path / "run" / "checkpoints")
    ckpt.save(tmp_path / "run", 2, state)
    warned = []
    with pytest.raises(NonFiniteError, match=r"seed\(s\) \[1\].*updates 3\.\.4.*last checkpoint is update 2"):
        train_tiny(config, tmp_path / "run", resume=True, log=warned.append, num_agents=SIZES)
    assert ckpt.latest_step(tmp_path / "run") == 2
    rows = [r for r in ckpt.read_metrics(tmp_path / "run") if r["update"] > 2]
    assert {(r["update"], r["seed"]) for r in rows if r["nonfinite"]} == {(3, 1), (4, 1)}
    assert all(np.isfinite(r["loss"]) for r in rows if r["seed"] != 1)
    assert any("seed(s) [1]" in w for w in warned)
    _, rows = train_tiny(config, tmp_path / "run", resume=True, num_agents=SIZES, on_nonfinite="continue")
    assert ckpt.latest_step(tmp_path / "run") == 4 and rows[-1]["update"] == 4


def test_a_background_save_is_whole_when_the_saver_closes_also_after_an_error(tmp_path):
    """``Saver`` writes while the caller goes on; leaving its block waits for the write, also when the
    block raises, so a run never stops with a checkpoint half-written; a save waits for the previous one."""
    state = {"w": jnp.arange(4.0), "n": jnp.int32(7)}
    with ckpt.Saver(tmp_path / "run", keep=3) as saver:
        saver.save(1, state)
        saver.save(2, jax.tree.map(lambda x: x + 1, state))
    assert ckpt.all_steps(tmp_path / "run") == [1, 2]
    with pytest.raises(RuntimeError, match="the segment failed"):
        with ckpt.Saver(tmp_path / "run", keep=3) as saver:
            saver.save(3, jax.tree.map(lambda x: x + 2, state))
            raise RuntimeError("the segment failed")
    assert ckpt.all_steps(tmp_path / "run") == [1, 2, 3]
    _, back = ckpt.restore(tmp_path / "run", state, 3, check=False)
    np.testing.assert_array_equal(back["w"], np.arange(4.0) + 2)
    assert int(back["n"]) == 9


def test_checkpoint_refuses_an_incompatible_config(tmp_path):
    config = TINY
    train_tiny(config, tmp_path / "run")
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "run").rglob("*") if p.is_file()}
    with pytest.raises(ckpt.CheckpointError, match="already holds checkpoints"):
        train_tiny(config, tmp_path / "run")
    with pytest.raises(ckpt.CheckpointError, match="policy.gru_hidden"):
        train_tiny(config.replace(**{"policy.gru_hidden": 32}), tmp_path / "run", resume=True)
    with pytest.raises(ckpt.CheckpointError, match="variant"):
        train_tiny(config.replace(variant="no_stability"), tmp_path / "run", resume=True)
    # nothing was overwritten by the refused runs
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "run").rglob("*") if p.is_file()} == before
    # a longer budget is fine: resuming just continues
    _, rows = train_tiny(config.replace(total_env_steps=8 * 25 * 4), tmp_path / "run", resume=True)
    assert rows[-1]["update"] == 4


@pytest.mark.parametrize(
    "field, value",
    [
        ("lr", -1.0),
        ("num_envs", 0),
        ("num_minibatches", 3),
        ("gamma", 1.5),
        ("variant", "bogus"),
        ("clip_eps", 0.0),
        ("num_agents", 9),
        ("total_env_steps", 10),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**{field: value})


def test_centralized_actor_needs_its_training_n():
    with pytest.raises(ValueError, match="centralized"):
        TrainConfig(variant="centralized_actor", num_agents=3, env=EnvParams(max_agents=5))


def test_config_round_trips_through_json_and_flat_overrides():
    c = TrainConfig().replace(**{"lr": 1e-3, "env.num_obstacles": 0, "policy.actor_mlp": (32, 32)})
    assert TrainConfig.from_dict(json.loads(c.to_json())) == c
    assert c.env.num_obstacles == 0 and c.policy.actor_mlp == (32, 32)
    with pytest.raises(ValueError, match="env.bogus"):
        c.replace(**{"env.bogus": 1})
    # a policy field that depends on the variant, set together with it as flags are
    import argparse

    from mad_gnn.cli.flags import add_config_flags, config_from_args

    ap = argparse.ArgumentParser()
    add_config_flags(ap)
    args = ap.parse_args(["--variant", "no_stability", "--policy.no-stability-action", "tanh"])
    tanh = config_from_args(args)
    assert tanh.policy.variant == "no_stability" and tanh.policy.no_stability_action == "tanh"
    assert TrainConfig.from_dict(json.loads(tanh.to_json())) == tanh
    with pytest.raises(ValueError, match="no_stability_action"):
        TrainConfig().replace(**{"policy.no_stability_action": "tanh"})


def sharding_check(*args):
    """``python -m tests.sharding_check *args`` on 4 virtual CPU devices: its JSON."""
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4",
    }
    res = subprocess.run(
        [sys.executable, "-m", "tests.sharding_check", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_a_sharded_policy_step_equals_the_one_device_step():
    """The fast proxy of the slow test below: with 4 (virtual CPU) devices, a vmapped policy step of 4
    seeds (each its own parameters, team size and key) sharded one seed per device computes the
    actions of the one-device program, to float32 rounding."""
    out = sharding_check("--policy-step")
    assert out["devices"] == 4 and "seeds" in out["sharding"]
    assert out["max_abs_action"] > 0.1  # the actions are not trivially zero
    assert out["max_abs_diff"] < 1e-5 * max(1.0, out["max_abs_action"]), out


@pytest.mark.slow
def test_sharded_sweep_equals_unsharded(sweep):
    """With 4 (virtual CPU) devices the seed axis is sharded, one seed per device; the same
    trainer runs unsharded here. They agree to float32 rounding, not bit for bit: the partitioned
    program runs a batch of 1 per device and XLA:CPU picks kernels (so summation order) by shape
    (and the subprocess compiles at conftest's level 0, which it runs once, the sweep at RUN_LONG).
    Measured over the first 2,000 parameters of each seed, both at level 0: the largest difference is 8.5e-5 lr
    (one Adam step is about lr), the median 0; two seeds' keys swapped give a median of 320 lr and
    move 98% of the coordinates by more than 0.1 lr. The bounds below sit 600x above the first and
    far below the second. Slow (a benchmark-sized compile in a subprocess): the policy-step proxy
    above runs in the default suite."""
    sharded = sharding_check()
    assert sharded["devices"] == 4 and "seeds" in sharded["sharding"]
    _, (state, metrics) = sweep
    unsharded = summary(state, metrics)
    np.testing.assert_allclose(sharded["returns"], unsharded["returns"], rtol=1e-4, atol=1e-4)
    diff = np.abs(np.asarray(sharded["params"]) - np.asarray(unsharded["params"])) / TINY.lr
    assert diff.max() < 0.05, diff.max()
    assert np.median(diff) < 1e-3, np.median(diff)


def test_runs_saved_before_a_field_existed_read_with_the_value_they_had(tmp_path):
    """A config.json written before ``policy.graph`` (and the critic and entropy options) existed
    describes an ego-graph policy without them; the actor's parameters fit both modes, so reading
    it with the current defaults would silently change the policy."""
    saved = TINY.to_dict()
    for name in ("graph", "critic_time", "critic_layer_norm"):
        del saved["policy"][name]
    del saved["entropy_bonus"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    old = ckpt.read_config(tmp_path)
    assert old.policy.graph == "ego" and old.policy.critic_time is False and old.policy.critic_layer_norm is False
    assert old.entropy_bonus == "gaussian"
    ckpt.write_config(tmp_path, TINY)
    assert ckpt.read_config(tmp_path) == TINY


# --------------------------------------------------------------------------------------------
# the learning path, piece by piece: value normaliser, advantages and credit, minibatches, loss


def test_value_norm_round_trip_debiasing_and_mask():
    from mad_gnn.loss import ValueNorm

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(3.0, 2.0, size=(25, 4, 3)), jnp.float32)
    mask = jnp.asarray(rng.random((25, 4, 3)) < 0.7)
    vn = ValueNorm.create().update(x, mask, 0.99999)
    # debiased: after one update the statistics are the batch's own, though beta is ~1
    mean, std = vn.stats()
    xm = np.asarray(x)[np.asarray(mask)]
    np.testing.assert_allclose(mean, xm.mean(), rtol=1e-3)
    np.testing.assert_allclose(std, xm.std(), rtol=1e-3)
    np.testing.assert_allclose(vn.denormalize(vn.normalize(x)), x, rtol=1e-5, atol=1e-5)
    # masked entries do not count: changing them changes nothing
    junk = jnp.where(mask, x, 1e6)
    np.testing.assert_array_equal(jax.tree.leaves(ValueNorm.create().update(junk, mask, 0.99999)), jax.tree.leaves(vn))
    # a second batch (beta 0.5) gives the debiased weighted average: batch 1 weighs 0.5 (1 - 0.99999)
    vn2 = vn.update(x + 10.0, mask, 0.5)
    w1, w2 = 0.5 * (1 - 0.99999), 0.5
    np.testing.assert_allclose(vn2.stats()[0], (w1 * xm.mean() + w2 * (xm.mean() + 10)) / (w1 + w2), rtol=1e-4)


@pytest.fixture(scope="module")
def batch():
    """One rollout of the TINY problem at N = 2 of 3 slots (one padded slot), its advantages, and
    a first minibatch of 4 episodes. The state is seed 1 (N = 2) of the sweep's initial states, from
    the shared program's trainer: its init is compiled once, for the sweep."""
    trainer, init, _ = tiny_programs(TINY)
    state = jax.tree.map(lambda x: x[1], init(jax.random.split(jax.random.PRNGKey(0), 4), SIZES))
    assert int(state.num_agents) == 2
    traj = jax.jit(trainer.rollout)(state.params, jax.random.PRNGKey(4), state.num_agents)
    adv, targets, vn, v = jax.jit(trainer.advantages)(state.params, traj, state.value_norm)
    idx = jnp.arange(4)
    mb = jax.tree.map(lambda x: jnp.take(x, idx, axis=1), (traj, adv, targets))
    return trainer, state, traj, (adv, targets, vn, v), mb


def test_each_environment_gets_its_own_reset_and_disturbances(batch):
    _, _, traj, _, _ = batch
    obs = traj.obs
    scene0 = np.asarray(obs.nodes[0])  # (B, E, 6): agents, goals and obstacles at reset
    B = scene0.shape[0]
    assert len({scene0[b].tobytes() for b in range(B)}) == B
    w = np.asarray(obs.disturbance[3])  # (B, A, 4) a few steps in: the sampled process
    real = np.asarray(obs.agent_mask[3])
    assert len({w[b][real[b]].tobytes() for b in range(B)}) == B
    assert np.all(w[~real] == 0.0)


@pytest.mark.parametrize("shared", [False, True])
def test_reward_credit_and_advantage_normalisation_with_padded_agents(batch, shared):
    """Every real agent is credited at every step with its own reward (``shared_reward=False``, the
    default) or with the team reward (GAE in float64 from the stored rewards and values); the
    normalisation's statistics and the value normaliser see only real agents; padded slots get
    advantage 0. Both credits run on the same rollout."""
    _, state, traj, (adv, targets, vn, v), _ = batch
    assert not TINY.shared_reward
    if shared:  # the fixture's advantages are the default (own) credit's
        trainer = make_trainer(TINY.replace(shared_reward=True))
        adv, targets, vn, v = jax.jit(trainer.advantages)(state.params, traj, state.value_norm)
    mask = np.asarray(traj.obs.agent_mask)
    assert (~mask).any() and mask.any()
    val = np.asarray(v, np.float64)
    r = (
        np.asarray(traj.team_reward, np.float64)[..., None] * np.ones_like(val)
        if shared
        else np.asarray(traj.reward, np.float64)
    )
    if not shared:  # the own rewards are the team reward's terms
        np.testing.assert_allclose(np.where(mask, r, 0).sum(-1), np.asarray(traj.team_reward), rtol=1e-5, atol=1e-4)
    T = r.shape[0]
    raw = np.zeros_like(val)
    acc = np.zeros_like(val[0])
    for t in reversed(range(T)):
        nv = val[t + 1] if t + 1 < T else 0.0
        acc = r[t] + TINY.gamma * nv - val[t] + TINY.gamma * TINY.gae_lambda * acc
        raw[t] = acc
    np.testing.assert_allclose(np.asarray(targets)[mask], (raw + val)[mask], rtol=1e-4, atol=1e-3)
    a = np.asarray(adv)
    assert np.all(a[~mask] == 0.0)
    np.testing.assert_allclose(a[mask].mean(), 0.0, atol=1e-5)
    np.testing.assert_allclose(a[mask].std(), 1.0, rtol=1e-4)
    want = (raw[mask] - raw[mask].mean()) / raw[mask].std()
    np.testing.assert_allclose(a[mask], want, rtol=1e-3, atol=1e-3)
    from mad_gnn.loss import ValueNorm

    ref = ValueNorm.create().update(
        jnp.asarray(np.asarray(targets)[mask]), jnp.ones(int(mask.sum()), bool), TINY.value_norm_beta
    )
    np.testing.assert_allclose(jax.tree.leaves(vn), jax.tree.leaves(ref), rtol=1e-5)


def test_each_episode_is_used_exactly_once_per_epoch(batch):
    trainer = batch[0]
    idx = np.asarray(trainer.schedule(jax.random.PRNGKey(0)))
    assert idx.shape == (TINY.update_epochs, TINY.num_minibatches, TINY.minibatch_envs)
    for e in range(TINY.update_epochs):
        assert sorted(idx[e].ravel().tolist()) == list(range(TINY.num_envs))
    assert not np.array_equal(idx[0], idx[1])  # reshuffled every epoch


def test_ppo_loss_terms_signs_and_value_targets(batch):
    """At the behaviour parameters the ratio is 1, so the clipped surrogate's loss is -mean(adv);
    the entropy bonus enters with a minus sign (more entropy, lower loss); the value loss is the
    Huber loss against the *normalised* targets."""
    trainer, state, _, (_, _, vn, _), mb = batch
    traj, adv, targets = mb
    mask = traj.obs.agent_mask
    loss, st = jax.jit(trainer.loss)(state.params, mb, vn)
    np.testing.assert_allclose(st["pg_loss"], -float(np.asarray(adv)[np.asarray(mask)].mean()), atol=1e-4)
    np.testing.assert_allclose(
        loss, st["pg_loss"] + TINY.vf_coef * st["v_loss"] - TINY.ent_coef * st["entropy"], rtol=1e-6
    )
    import optax

    from mad_gnn.loss import masked_mean

    v_pred = jax.jit(jax.vmap(jax.vmap(trainer.policy.value, in_axes=(None, 0)), in_axes=(None, 0)))(
        state.params, traj.obs
    )
    want = masked_mean(optax.huber_loss(v_pred, vn.normalize(targets), delta=TINY.huber_delta), mask)
    np.testing.assert_allclose(st["v_loss"], want, rtol=1e-5)
    # the entropy bonus's sign: raising log sigma raises the entropy and lowers the loss
    wider = jax.tree.map(lambda x: x, state.params)  # a copy of the dict structure
    wider["actor"]["direction"]["log_std"] = state.params["actor"]["direction"]["log_std"] + 0.1
    _, st2 = jax.jit(trainer.loss)(wider, mb, vn)
    assert st2["entropy"] > st["entropy"]


def test_a_ppo_step_raises_the_surrogate_it_optimised(batch):
    """One gradient step on a minibatch (the trainer's optimiser) raises that minibatch's clipped
    surrogate and lowers its value loss: the gradient points the right way."""
    import optax

    from mad_gnn.ppo import _optimizer

    trainer, state, _, (_, _, vn, _), mb = batch
    tx = _optimizer(TINY.replace(lr=1e-4, critic_lr=1e-4), state.params)

    @jax.jit
    def step(params):
        (_, st0), g = jax.value_and_grad(trainer.loss, has_aux=True)(params, mb, vn)
        upd, _ = tx.update(g, tx.init(params), params)
        return st0, trainer.loss(optax.apply_updates(params, upd), mb, vn)[1]

    st0, st1 = step(state.params)
    assert -st1["pg_loss"] > -st0["pg_loss"], (st0["pg_loss"], st1["pg_loss"])
    assert st1["v_loss"] < st0["v_loss"]
