"""A magnitude of prescribed gain and the small-gain certificate (``mad_gnn.small_gain``).

``PolicyConfig.magnitude_gain = gamma`` bounds the magnitude's l2 gain by ``gamma`` for any parameters
and any graph; ``loop_gain`` measures the plant's gain from the policy's correction to the
reconstructed disturbance (checked against an independent state-space computation), and a policy
the certificate covers converges on a plant whose mass the model gets wrong by a factor of two,
whatever its direction does.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import navigation as nav
from envs.navigation import EnvParams
from mad_gnn import small_gain
from mad_gnn.policy import PolicyConfig, estimate_magnitude_gain, make_policy
from tests.test_stability import adversarial
from tests.tiny import fresh_params

fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
ENV = EnvParams(max_agents=6, num_obstacles=0, episode_length=100)
SPEC = nav.spec(ENV)
SMALL = dict(mag_gnn_features=(16,), actor_mlp=(32,), gru_hidden=32, lru_states=16, lru_out=16, ssm_hidden=16)


# --------------------------------------------------------------------------------------------
# the prescribed gain


@pytest.fixture(scope="module")
def prescribed():
    policy = make_policy(PolicyConfig(magnitude_gain=1.5, **SMALL), SPEC)

    @fast_jit
    def program(params, k_env, k_est, n, scale, rho):
        params = adversarial(params, scale, rho)
        obs, _ = nav.reset(k_env, ENV, n)
        est = estimate_magnitude_gain(policy, params, obs, k_est, horizon=8, steps=60, lr=0.1, restarts=2)
        return est, policy.magnitude_gain_bound(params)

    return policy, program


@settings(max_examples=4, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 6),
    scale=st.sampled_from([0.5, 5.0]),
    rho=st.sampled_from([0.5, 0.999]),
)
def test_prescribed_gain_holds_for_any_parameters(prescribed, seed, n, scale, rho):
    policy, program = prescribed
    k_init, k_env, k_est = jax.random.split(jax.random.PRNGKey(seed), 3)
    est, bound = program(fresh_params(policy.config, k_init), k_env, k_est, n, scale, rho)
    print(f"N={n} scale={scale} rho={rho}: empirical gain {float(est):.4g} <= prescribed 1.5")
    assert float(bound) == pytest.approx(1.5, rel=1e-5)
    assert 0 < float(est) <= 1.5 * (1 + 1e-5)


def test_prescribed_gain_has_finite_gradients_and_zero_in_zero_out(prescribed):
    policy, _ = prescribed
    params = fresh_params(policy.config, jax.random.PRNGKey(0))
    obs, _ = nav.reset(jax.random.PRNGKey(1), ENV, 4)

    def magnitude(p, o):
        return policy.step(p, policy.initial_carry(), o)[1].magnitude

    grads = fast_jit(jax.grad(lambda p: jnp.sum(magnitude(p, obs))))(params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    zero = obs.replace(disturbance=jnp.zeros_like(obs.disturbance))
    assert (np.asarray(fast_jit(magnitude)(params, zero)) == 0).all()


def test_prescribed_gain_needs_a_magnitude():
    with pytest.raises(ValueError, match="magnitude_gain"):
        make_policy(PolicyConfig(variant="no_stability", magnitude_gain=1.0), SPEC)
    with pytest.raises(ValueError, match="magnitude_gain"):
        PolicyConfig(magnitude_gain=-1.0)


# --------------------------------------------------------------------------------------------
# the plant's loop gain


def state_space_gain(env: EnvParams, model_mass: float) -> float:
    """The H-infinity norm of ``v -> w`` for one agent at rest, from navigation's equations written
    out here: ``vel' = (1 - c) vel + s u dt / m``, ``p' = p + vel' dt``, ``u = (g - p) + v``; the model
    predicts with ``model_mass``, so ``w = s u dt (1/m - 1/m_model) [dt, 1]`` per axis."""
    dt, c, s, m = env.dt, env.damping, env.sensitivity, env.mass
    k = s * dt / m
    a = np.array([[1.0 - k * dt, (1.0 - c) * dt], [-k, 1.0 - c]])  # state [p - g, vel] under u = -(p - g)
    b = np.array([k * dt, k])
    scale = abs(s * dt * (1.0 / m - 1.0 / model_mass)) * math.hypot(dt, 1.0)
    peak = 0.0
    for w in np.linspace(0.0, np.pi, 20001):
        x = np.linalg.solve(np.exp(1j * w) * np.eye(2) - a, b)  # (zI - A)^-1 B
        peak = max(peak, abs(1.0 - x[0]))  # u = v - (p - g)
    return scale * peak


@pytest.mark.parametrize("model_mass", [0.5, 1.2])
def test_loop_gain_matches_the_state_space_norm(model_mass):
    env = ENV.replace(nominal_mass=model_mass)
    measured = fast_jit(lambda k: small_gain.loop_gain(nav.Navigation(), env, k, 3, horizon=300)["gain"])(
        jax.random.PRNGKey(0)
    )
    expected = state_space_gain(ENV, model_mass)
    print(f"model mass {model_mass}: loop gain {float(measured):.5f}, state space {expected:.5f}")
    assert float(measured) == pytest.approx(expected, rel=0.01)


def test_an_exact_model_has_zero_loop_gain_and_certifies_any_gain():
    report = fast_jit(lambda k: small_gain.loop_gain(nav.Navigation(), ENV, k, 3, horizon=50))(jax.random.PRNGKey(0))
    assert float(report["gain"]) == 0.0
    assert small_gain.certificate(1e6, float(report["gain"]), 2)["holds"]


def test_largest_certified_model_error_is_where_the_condition_first_fails():
    errors = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    found = small_gain.largest_certified(
        nav.Navigation(),
        lambda e: ENV.replace(nominal_mass=1.0 - e),
        errors,
        gamma=2.0,
        key=jax.random.PRNGKey(0),
        num_agents=2,
        horizon=150,
    )
    gains = np.asarray(found["gains"])
    assert (
        gains[0] < 1e-6 and (np.diff(gains) > 0).all()
    )  # float32 rounding at zero error; a larger error, a larger gain
    first_fail = next(i for i, ok in enumerate(found["holds"]) if not ok)
    assert all(found["holds"][:first_fail]) and found["largest"] == errors[first_fail - 1]
    assert 2 * math.sqrt(2) * gains[first_fail] >= 1.0 > 2 * math.sqrt(2) * gains[first_fail - 1]


# --------------------------------------------------------------------------------------------
# certified cases converge


@pytest.fixture(scope="module")
def certified_loop():
    """The model's mass half the plant's: the base controller alone settles, and the shipped policy does
    not (docs/robustness.md). The largest certified gamma comes from the loop gain; the policy gets 90% of
    it, with random, adversarially scaled parameters and a direction pushing straight away from the goal."""
    env = ENV.replace(nominal_mass=0.5)
    gain = float(fast_jit(lambda k: small_gain.loop_gain(nav.Navigation(), env, k, 3)["gain"])(jax.random.PRNGKey(0)))
    gamma = 0.9 * small_gain.certificate(1.0, gain, 2)["largest_gamma"]
    policy = make_policy(PolicyConfig(magnitude_gain=gamma, **SMALL), SPEC)
    horizon = 300

    def run(params, k_env, n, scale):
        params = adversarial(params, scale, 0.999)
        obs, state = nav.reset(k_env, env, n)

        def body(c, _):
            state, obs, carry = c
            carry, rec = policy.act(params, carry, obs, jax.random.PRNGKey(0), True)
            goal = obs.agent_obs[:, 4:6]
            away = -goal / jnp.maximum(jnp.linalg.norm(goal, axis=-1, keepdims=True), 1e-12)
            u = (rec.u_base + rec.magnitude[:, None] * away) * obs.agent_mask[:, None]
            obs, state, *_ = nav.step(k_env, state, u, env, disturbance=jnp.zeros((env.max_agents, 4)))
            return (state, obs, carry), jnp.linalg.norm(nav.error_state(state))

        e0 = jnp.linalg.norm(nav.error_state(state))
        _, e = jax.lax.scan(body, (state, obs, policy.initial_carry()), None, length=horizon)
        return e0, e[-1], jnp.max(e)

    program = fast_jit(jax.vmap(run, in_axes=(0, 0, 0, None)))
    return policy, gamma, program


@pytest.mark.parametrize("scale", [1.0, 30.0])
def test_certified_policies_converge_under_the_model_error(certified_loop, scale):
    policy, gamma, program = certified_loop
    keys = jax.random.split(jax.random.PRNGKey(7), 6)
    params = jax.tree.map(lambda *x: jnp.stack(x), *[fresh_params(policy.config, k) for k in keys])
    n = jnp.asarray([1, 2, 3, 4, 5, 6])
    e0, e_end, e_max = (np.asarray(x) for x in program(params, jax.random.split(jax.random.PRNGKey(8), 6), n, scale))
    print(f"gamma {gamma:.3f}: ||e_0|| {e0.min():.2f}..{e0.max():.2f} -> ||e_T|| max {e_end.max():.2e}")
    assert (e_end < 1e-3 * e0).all()


def test_a_centralized_magnitude_takes_the_prescribed_gain_too():
    policy = make_policy(PolicyConfig(variant="centralized_actor", magnitude_gain=0.5, **SMALL), SPEC)
    params = policy.init(jax.random.PRNGKey(0))
    obs, _ = nav.reset(jax.random.PRNGKey(1), ENV, ENV.max_agents)
    est = fast_jit(lambda p, o, k: estimate_magnitude_gain(policy, p, o, k, horizon=6, steps=40, restarts=2))(
        params, obs, jax.random.PRNGKey(2)
    )
    assert float(policy.magnitude_gain_bound(params)) == pytest.approx(0.5, rel=1e-5)
    assert 0 < float(est) <= 0.5 * (1 + 1e-5)
