"""Training runs: the optimiser's switches, and learning itself (the checkpoint and resume tests live
in test_ppo, beside the compiled program they share)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.navigation import EnvParams
from mad_gnn.policy import PolicyConfig
from mad_gnn.ppo import make_train, make_trainer
from tests.tiny import RATIO_ROUNDING, RUN_LONG, tiny


@pytest.mark.slow
def test_ppo_learns_on_a_tiny_problem():
    """PPO improves the return by a clear margin on N=2 without obstacles (no-stability variant,
    whose untrained policy starts far from the goal-seeking base controller, so learning shows)."""
    config = tiny(
        variant="no_stability",
        num_agents=2,
        env=EnvParams(max_agents=2, num_obstacles=0),
        num_envs=32,
        num_minibatches=4,
        update_epochs=10,
        total_env_steps=32 * 25 * 30,
        policy=PolicyConfig(),
    )
    _, metrics = jax.jit(make_train(config), compiler_options=RUN_LONG)(jax.random.PRNGKey(0))
    ret = np.asarray(metrics["episode_return"])
    first, last = ret[:5].mean(), ret[-5:].mean()
    assert last > first + 15, (first, last)  # observed: about -60 -> -25
    assert np.all(np.asarray(metrics["ratio_dev_first"]) < RATIO_ROUNDING)


def test_ppo_learns_the_mad_policy_on_a_tiny_problem():
    """MAD-GNN improves on its base controller at N=1 without obstacles, with the default
    configuration: the direction learns to add ``M tanh(y)`` toward the goal (observed with the
    defaults: first 5 updates -1, last 5 +43; goal reach 0.26 -> 0.96); the critic learns to
    predict returns on episodes it has not trained on (explained variance on each update's fresh
    episodes, observed 0.11 over the first 5 updates, 0.63 over the last 10); and every update
    stays proximal (observed approx KL <= 0.025; the ill-conditioned scalar log M gave 0.9-2.6, see
    the slow ``test_mad_updates_stay_proximal``). Compiled at full optimisation (``RUN_LONG``; at
    conftest's level 0 the numbers are -1, +41, 0.94, 0.57, 0.022). The fast proxy of the slow N=5
    test below."""
    config = tiny(
        num_agents=1,
        env=EnvParams(max_agents=1, num_obstacles=0),
        num_envs=32,
        update_epochs=4,
        num_minibatches=2,
        total_env_steps=32 * 25 * 40,
        policy=PolicyConfig(),
    )
    _, metrics = jax.jit(make_train(config), compiler_options=RUN_LONG)(jax.random.PRNGKey(0))
    ret = np.asarray(metrics["episode_return"])
    first, last = ret[:5].mean(), ret[-5:].mean()
    assert last > first + 10, (first, last)
    assert np.asarray(metrics["goal_reach_rate"])[-5:].mean() > np.asarray(metrics["goal_reach_rate"])[:5].mean()
    ev = np.asarray(metrics["explained_variance"])
    assert ev[-10:].mean() > 0.2 and ev[-10:].mean() > ev[:5].mean() + 0.15, ev
    assert float(np.max(metrics["approx_kl"])) < 0.05, metrics["approx_kl"]  # ill-conditioned log M: 0.9-2.6
    assert np.all(np.asarray(metrics["ratio_dev_first"]) < RATIO_ROUNDING)


def test_magnitude_lr_scale_zero_freezes_the_magnitude_and_target_kl_stops_early():
    """A tiny ``target_kl`` stops after the first gradient step (KL 0 before it, > 0 after);
    ``magnitude_lr_scale=0`` leaves the magnitude operator exactly unchanged while the rest learns."""
    config = tiny(update_epochs=2, num_minibatches=2, total_env_steps=8 * 25, magnitude_lr_scale=0.0, target_kl=1e-9)
    trainer = make_trainer(config)
    s0 = jax.jit(trainer.init)(jax.random.PRNGKey(0))  # jitted: op by op is slower
    s1, m = jax.jit(trainer.update)(s0)
    assert int(m["grad_steps"]) == 1
    for a, b in zip(jax.tree.leaves(s0.params["actor"]["magnitude"]), jax.tree.leaves(s1.params["actor"]["magnitude"])):
        np.testing.assert_array_equal(a, b)
    moved = [
        float(jnp.abs(a - b).max())
        for a, b in zip(
            jax.tree.leaves(s0.params["actor"]["direction"]), jax.tree.leaves(s1.params["actor"]["direction"])
        )
    ]
    assert max(moved) > 0


@pytest.mark.slow
def test_mad_updates_stay_proximal():
    """The MAD policy's PPO updates stay near the old policy (a regression test for the ill-conditioned
    log M: with the scalar |s| magnitude, clip 1e-6 and a full magnitude step, this setting measured
    approx KL 0.9-2.6 and clip fraction 0.3-0.56 per update; with the defaults 0.002-0.007 and <= 0.04)."""
    config = tiny(
        env=EnvParams(max_agents=2, num_obstacles=1),
        num_envs=16,
        update_epochs=4,
        num_minibatches=2,
        total_env_steps=16 * 25 * 4,
        policy=PolicyConfig(),
    )
    _, m = jax.jit(make_train(config))(jax.random.PRNGKey(0))
    assert float(np.max(m["approx_kl"])) < 0.05, m["approx_kl"]
    assert float(np.max(m["clip_frac"])) < 0.15, m["clip_frac"]
    assert not np.any(np.asarray(m["nonfinite"]))


@pytest.mark.slow
def test_default_config_at_n5_keeps_up_with_the_original_implementation():
    """The default configuration at N=5 (own-reward credit), 1 seed, 200k env steps (64
    updates; about 15 min on a 2-core CPU): the mean return of the updates within 8k steps of
    100k and of 200k is at least the original implementation's mean over its seeds there
    (../shared/reference/authors_learning_curves.csv: -43 and +27), and no update is non-finite.
    With team credit and an initial magnitude of 1x the CLI's seed 0 was at +30 and +28 there; with
    the other defaults and 4 epochs x 8 minibatches, +26 and +185 (docs/design_choices.md); the
    default 2 x 16's 5-seed mean was +40 and +216. This test's own key has not been run with the
    current defaults."""
    from experiments.paper.reference import at, reference_curves
    from mad_gnn.config import TrainConfig

    config = TrainConfig(num_agents=5, total_env_steps=64 * 3200)
    _, m = jax.jit(make_train(config), compiler_options=RUN_LONG)(jax.random.PRNGKey(0))
    steps, ret = np.asarray(m["env_steps"]), np.asarray(m["episode_return"])
    assert not np.any(np.asarray(m["nonfinite"]))
    ref = reference_curves("mad_gnn")
    for point in (100_000, 200_000):
        want = float(np.mean([at(s, r, point) for s, r in ref.values()]))
        assert at(steps, ret, point) >= want, (point, at(steps, ret, point), want)
