"""The magnitude's internal model of constant disturbances (``PolicyConfig.washout``): the LRU reads
its input less the input's tracked constant part. Corollary 1's gain bound holds with it for any
parameters, a zero disturbance still gives ``u = u_base`` exactly, and a disturbance that settles to
a constant (a model error at the plant's new equilibrium, a sustained step) switches the magnitude
off, where without it the magnitude stays on."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import navigation as nav
from envs.navigation import EnvParams
from mad_gnn.conformance import any_parameters
from mad_gnn.policy import PolicyConfig, make_policy

ENV = EnvParams(max_agents=3, num_obstacles=1, episode_length=60)
SPEC = nav.spec(ENV)
T = 60


def policy_of(washout):
    return make_policy(PolicyConfig(washout=washout, mag_gnn_features=(16,), actor_mlp=(32,)), SPEC)


def run(policy, params, obs, w_seq):
    """Actions of ``policy`` over ``T`` steps with the disturbance ``w_seq (T, A, 4)`` (the rest of the
    observation fixed), deterministically."""

    def body(carry, inp):
        w, t = inp
        carry, rec = policy.act(params, carry, obs.replace(disturbance=w, t=t), jax.random.PRNGKey(0), True)
        return carry, rec

    return jax.lax.scan(body, policy.initial_carry(), (w_seq, jnp.arange(T, dtype=jnp.int32)))[1]


@pytest.fixture(scope="module")
def setting():
    obs, _ = jax.jit(nav.reset, static_argnums=(1, 2))(jax.random.PRNGKey(0), ENV, 3)
    return obs


@pytest.mark.parametrize("washout", [0.0, 0.3, 0.8])
def test_the_gain_bound_holds_for_any_parameters(setting, washout):
    """``sum_t ||u_t - u_base,t||^2 <= m gamma(SSM)^2 gamma(Phi)^2 sum_t ||w_t||^2`` (Corollary 1) over
    random parameters and disturbance sequences: the washout's gain is below 1, so the bound is the
    magnitude's own."""
    policy = policy_of(washout)
    obs = setting
    degree = jnp.max(jnp.sum(obs.adj, axis=-1))

    @jax.jit
    def margin(key):
        k_p, k_w = jax.random.split(key)
        params = any_parameters(policy, k_p)
        w = jax.random.normal(k_w, (T, 3, SPEC.disturbance_dim)) * jnp.exp(-0.05 * jnp.arange(T))[:, None, None]
        recs = run(policy, params, obs, w)
        lhs = jnp.sum((recs.action - recs.u_base) ** 2)
        bound = policy.magnitude_gain_bound(params, degree)
        return SPEC.action_dim * bound**2 * jnp.sum(w**2) - lhs, lhs

    for key in jax.random.split(jax.random.PRNGKey(1), 4):
        m, lhs = margin(key)
        assert float(lhs) > 0 and float(m) >= 0, (float(m), float(lhs))


def test_zero_disturbance_gives_the_base_action_exactly(setting):
    policy = policy_of(0.5)
    params = any_parameters(policy, jax.random.PRNGKey(2))
    recs = jax.jit(lambda p: run(policy, p, setting, jnp.zeros((T, 3, SPEC.disturbance_dim))))(params)
    np.testing.assert_array_equal(np.asarray(recs.action), np.asarray(recs.u_base))


def test_a_constant_residual_switches_the_magnitude_off_only_with_the_internal_model(setting):
    """``w_t = c`` for every t (the residual of a model that does not know a step): with the washout
    the magnitude decays geometrically to nothing; without it, it stays on."""
    c = jax.random.normal(jax.random.PRNGKey(3), (3, SPEC.disturbance_dim)) * 0.3
    w = jnp.broadcast_to(c, (T, 3, SPEC.disturbance_dim))
    ends = {}
    for washout in (0.0, 0.5):
        policy = policy_of(washout)
        params = any_parameters(policy, jax.random.PRNGKey(4))
        m = np.asarray(jax.jit(lambda p: run(policy, p, setting, w).magnitude)(params))
        ends[washout] = (m[:5].max(), m[-5:].max())
    peak_on, end_on = ends[0.0]
    peak_wash, end_wash = ends[0.5]
    assert end_on > 0.5 * peak_on > 0  # a persistent residual keeps the magnitude on
    assert peak_wash > 0 and end_wash < 1e-4 * peak_wash, ends  # the internal model lets it fade


def test_the_washout_is_validated_and_loads_as_off_in_older_runs():
    with pytest.raises(ValueError, match="PolicyConfig.washout"):
        PolicyConfig(washout=1.0)
    from mad_gnn.run import load_run

    config, _, _ = load_run("experiments/checkpoints/mad_gnn_n5")
    assert config.policy.washout == 0.0


def test_a_tiny_trained_grid_policy_with_the_internal_model_settles_after_a_trip():
    """Trained for two updates with the internal model on, the policy settles after a line trip
    and a generator trip its model does not know, in at least the share of episodes where droop
    alone settles, and no episode grows."""
    from envs.power_grid import PowerGridParams
    from mad_gnn.config import TrainConfig
    from mad_gnn.evaluate import evaluate
    from mad_gnn.ppo import make_train
    from tests.tiny import SMALL_POLICY

    env = PowerGridParams(max_agents=6, episode_length=50, substeps=4)
    config = TrainConfig(
        system="power_grid",
        env=env,
        num_agents=6,
        num_envs=4,
        num_minibatches=1,
        update_epochs=1,
        total_env_steps=4 * 50 * 2,
        policy=SMALL_POLICY.__class__(**{**SMALL_POLICY.__dict__, "washout": 0.5}),
    )
    state, _ = jax.jit(make_train(config))(jax.random.PRNGKey(0))
    for fault in ({"env.num_line_trips": 1}, {"env.generator_trip": True}):
        faulty = config.replace(**fault)
        ours = evaluate(faulty, state.params, [6], episodes=16, seed=3)[6]
        droop = evaluate(faulty, None, [6], episodes=16, seed=3, controller="base")[6]
        assert ours["converged"] >= droop["converged"] - 1e-9 and ours["error_ratio_max"] < 1.0, (fault, ours, droop)
