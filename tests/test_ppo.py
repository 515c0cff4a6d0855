"""PPO: correctness of the pieces, determinism, checkpoints and resume, sweeps over seeds and N."""
import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.navigation import EnvParams
from mad_gnn import checkpoint as ckpt
from mad_gnn.config import TrainConfig
from mad_gnn.ppo import gae, make_train, make_trainer
from mad_gnn.run import programs, train_run
from tests.sharding_check import summary

ROOT = pathlib.Path(__file__).resolve().parents[1]


def tiny(**kw):
    """The mechanics tests' problem: 4 seeds of up to 3 agents, 8 episodes per update, 2 x 2 gradient
    steps. Every mechanics test below runs the one compiled program ``programs(TINY).segment(2)``
    (2 updates), with the team sizes as data."""
    base = dict(num_agents=2, env=EnvParams(max_agents=3, num_obstacles=1), num_envs=8, num_minibatches=2,
                update_epochs=2, total_env_steps=8 * 25 * 2, checkpoint_every=2, num_seeds=4)
    base.update(kw)
    return TrainConfig(**base)


TINY = tiny()
RATIO_ROUNDING = 1e-3  # |ratio - 1| at the first minibatch: float32 rounding (test_first_ratios_are_one...)
SIZES = jnp.array([1, 2, 3, 2], jnp.int32)


def run_sweep(keys, sizes=SIZES, config=TINY):
    """(state, metrics) of 2 updates of ``len(keys)`` seeds in the shared compiled program."""
    _, init, segment = programs(config)
    state = init(keys, sizes)
    return segment(2)(state, jnp.arange(len(keys)))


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
        adv_1, _ = gae(jnp.asarray(ra[..., a]), jnp.asarray(v[..., a:a + 1]), 0.99, 0.95)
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
    _, _, segment = programs(TINY)
    np.testing.assert_array_equal(state.num_agents, SIZES)
    assert metrics["episode_return"].shape == (4, 2)
    # the same seed gives the same result; reordering the seeds reorders the results (nothing
    # leaks between the vmapped runs); other seeds give other results
    perm = np.array([2, 0, 3, 1])
    state2, metrics2 = run_sweep(keys[perm], SIZES[perm])
    assert segment(2)._cache_size() == 1 and programs(TINY)[1]._cache_size() == 1
    np.testing.assert_allclose(metrics2["episode_return"], np.asarray(metrics["episode_return"])[perm],
                               rtol=1e-5, atol=1e-4)
    p, p2 = jax.tree.leaves(state.params)[0], jax.tree.leaves(state2.params)[0]
    np.testing.assert_allclose(p2, np.asarray(p)[perm], rtol=1e-5, atol=1e-5)
    _, metrics3 = run_sweep(keys, SIZES)
    np.testing.assert_array_equal(metrics3["episode_return"], metrics["episode_return"])
    assert not np.allclose(np.asarray(p)[1], np.asarray(p)[3])  # seeds 1 and 3 share N = 2


def test_checkpoint_resume_is_bit_identical(tmp_path):
    config = tiny(total_env_steps=8 * 25 * 4)
    full_state, full_rows = train_run(config, tmp_path / "full", progress=False, log=lambda s: None, num_agents=SIZES)
    # a run "killed" after its first checkpoint, then resumed
    train_run(config, tmp_path / "killed", progress=False, stop_after_updates=2, log=lambda s: None, num_agents=SIZES)
    assert ckpt.latest_step(tmp_path / "killed") == 2
    with open(tmp_path / "killed" / "metrics.jsonl", "a") as f:  # a half-finished segment's log line
        f.write(json.dumps({"update": 3, "seed": 0}) + "\n")
    resumed_state, resumed_rows = train_run(config, tmp_path / "killed", resume=True, progress=False,
                                            log=lambda s: None, num_agents=SIZES)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(full_state), jax.device_get(resumed_state))
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]  # noqa: E731
    assert strip(resumed_rows) == strip(full_rows)
    assert strip(ckpt.read_metrics(tmp_path / "killed")) == strip(full_rows)
    assert (tmp_path / "full" / "learning_curve.png").stat().st_size > 1000
    assert json.loads((tmp_path / "full" / "config.json").read_text())["num_envs"] == 8


def test_checkpoint_refuses_an_incompatible_config(tmp_path):
    config = TINY
    train_run(config, tmp_path / "run", progress=False, log=lambda s: None)
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "run").rglob("*") if p.is_file()}
    with pytest.raises(ckpt.CheckpointError, match="already holds checkpoints"):
        train_run(config, tmp_path / "run", progress=False, log=lambda s: None)
    with pytest.raises(ckpt.CheckpointError, match="policy.gru_hidden"):
        train_run(config.replace(**{"policy.gru_hidden": 32}), tmp_path / "run", resume=True, progress=False)
    with pytest.raises(ckpt.CheckpointError, match="variant"):
        train_run(config.replace(variant="no_stability"), tmp_path / "run", resume=True, progress=False)
    # nothing was overwritten by the refused runs
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "run").rglob("*") if p.is_file()} == before
    # a longer budget is fine: resuming just continues
    _, rows = train_run(config.replace(total_env_steps=8 * 25 * 4), tmp_path / "run", resume=True,
                        progress=False, log=lambda s: None)
    assert rows[-1]["update"] == 4


@pytest.mark.parametrize("field, value", [
    ("lr", -1.0), ("num_envs", 0), ("num_minibatches", 3), ("gamma", 1.5), ("variant", "bogus"),
    ("clip_eps", 0.0), ("num_agents", 9), ("total_env_steps", 10),
])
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


def test_sharded_sweep_equals_unsharded(sweep):
    """With 4 (virtual CPU) devices the seed axis is sharded, one seed per device; the same
    program runs unsharded here. They agree to float32 rounding, not bit for bit: the partitioned
    program runs a batch of 1 per device and XLA:CPU picks kernels (so summation order) by shape.
    Adam normalises each coordinate's step to about lr, so a rounding-level gradient difference
    can move a coordinate whose gradient is near zero by up to ~2 lr per step: that bounds the
    largest parameter difference. A real difference (a seed's data or key mixed up) moves most
    coordinates, so the median difference must stay far below one Adam step."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"}
    res = subprocess.run([sys.executable, "-m", "tests.sharding_check"], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    sharded = json.loads(res.stdout.strip().splitlines()[-1])
    assert sharded["devices"] == 4 and "seeds" in sharded["sharding"]
    _, (state, metrics) = sweep
    unsharded = summary(state, metrics)
    np.testing.assert_allclose(sharded["returns"], unsharded["returns"], rtol=1e-4, atol=1e-4)
    diff = np.abs(np.asarray(sharded["params"]) - np.asarray(unsharded["params"]))
    steps = TINY.update_epochs * TINY.num_minibatches * 2  # 2 updates
    assert diff.max() <= 2 * TINY.lr * steps
    assert np.median(diff) < 0.01 * TINY.lr, np.median(diff)


@pytest.mark.slow
def test_ppo_learns_on_a_tiny_problem():
    """PPO improves the return by a clear margin on N=2 without obstacles (no-stability variant,
    whose untrained policy starts far from the goal-seeking base controller, so learning shows)."""
    config = tiny(variant="no_stability", num_agents=2, env=EnvParams(max_agents=2, num_obstacles=0), num_envs=32,
                  num_minibatches=4, update_epochs=10, total_env_steps=32 * 25 * 30)
    _, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(0))
    ret = np.asarray(metrics["episode_return"])
    first, last = ret[:5].mean(), ret[-5:].mean()
    assert last > first + 15, (first, last)  # observed: about -60 -> -25
    assert np.all(np.asarray(metrics["ratio_dev_first"]) < RATIO_ROUNDING)


def test_ppo_learns_the_mad_policy_on_a_tiny_problem():
    """MAD-GNN improves on its base controller at N=1 without obstacles: the direction learns to
    add ``M tanh(y)`` toward the goal (observed: first 5 updates about 0, last 5 about +20), and
    every update stays proximal (approx KL < 0.05; the ill-conditioned scalar log M gave 0.9-2.6,
    see the slow ``test_mad_updates_stay_proximal``; the clip fraction grows to ~0.2 as it learns)."""
    config = tiny(num_agents=1, env=EnvParams(max_agents=1, num_obstacles=0), num_envs=32, update_epochs=4,
                  num_minibatches=2, total_env_steps=32 * 25 * 40)
    _, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(0))
    ret = np.asarray(metrics["episode_return"])
    first, last = ret[:5].mean(), ret[-5:].mean()
    assert last > first + 10, (first, last)
    assert np.asarray(metrics["goal_reach_rate"])[-5:].mean() > np.asarray(metrics["goal_reach_rate"])[:5].mean()
    assert float(np.max(metrics["approx_kl"])) < 0.05, metrics["approx_kl"]  # ill-conditioned log M: 0.9-2.6
    assert np.all(np.asarray(metrics["ratio_dev_first"]) < RATIO_ROUNDING)


def test_magnitude_lr_scale_zero_freezes_the_magnitude_and_target_kl_stops_early():
    """A tiny ``target_kl`` stops after the first gradient step (KL 0 before it, > 0 after);
    ``magnitude_lr_scale=0`` leaves the magnitude operator exactly unchanged while the rest learns."""
    config = tiny(update_epochs=2, num_minibatches=2, total_env_steps=8 * 25, magnitude_lr_scale=0.0,
                  target_kl=1e-9)
    trainer = make_trainer(config)
    s0 = trainer.init(jax.random.PRNGKey(0))
    s1, m = jax.jit(trainer.update)(s0)
    assert int(m["grad_steps"]) == 1
    for a, b in zip(jax.tree.leaves(s0.params["actor"]["magnitude"]), jax.tree.leaves(s1.params["actor"]["magnitude"])):
        np.testing.assert_array_equal(a, b)
    moved = [float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(s0.params["actor"]["direction"]),
                                                         jax.tree.leaves(s1.params["actor"]["direction"]))]
    assert max(moved) > 0


@pytest.mark.slow
def test_mad_updates_stay_proximal():
    """The MAD policy's PPO updates stay near the old policy (a regression test for the ill-conditioned
    log M: with the scalar |s| magnitude, clip 1e-6 and a full magnitude step, this setting measured
    approx KL 0.9-2.6 and clip fraction 0.3-0.56 per update; with the defaults 0.002-0.007 and <= 0.04)."""
    config = tiny(env=EnvParams(max_agents=2, num_obstacles=1), num_envs=16, update_epochs=4, num_minibatches=2,
                  total_env_steps=16 * 25 * 4)
    _, m = jax.jit(make_train(config))(jax.random.PRNGKey(0))
    assert float(np.max(m["approx_kl"])) < 0.05, m["approx_kl"]
    assert float(np.max(m["clip_frac"])) < 0.15, m["clip_frac"]
    assert not np.any(np.asarray(m["nonfinite"]))


def test_runs_saved_before_the_graph_mode_read_as_ego(tmp_path):
    """A config.json written before ``policy.graph`` existed describes an ego-graph policy; the
    actor's parameters fit both modes, so reading it as the new default would change the policy."""
    saved = TINY.to_dict()
    del saved["policy"]["graph"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    assert ckpt.read_config(tmp_path).policy.graph == "ego"
    ckpt.write_config(tmp_path, TINY)
    assert ckpt.read_config(tmp_path) == TINY
