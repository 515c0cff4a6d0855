"""Navigation's base controller with integral action (``envs.navigation``,
``EnvParams.base_integral_gain``): ``u_base = (g - p) + k_i z``, ``z_t = z_{t-1} + (g - p_{t-1}) dt``."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import navigation as nav
from mad_gnn.conformance import check_conformance, check_disturbance

SYSTEM = nav.Navigation()
SMALL = dict(max_agents=4, num_obstacles=2, episode_length=6)  # tests/test_system_protocol.py's
KI = 0.5  # the recommended gain (the module's docstring)


def _rollout(params, key, num_agents, steps):
    """Reset and ``steps`` steps with random actions around the base controller, jitted."""

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        obs, state = nav.reset(k0, params, num_agents)

        def body(c, k):
            obs, state = c
            a = obs.u_base + jax.random.normal(k, (params.max_agents, 2))
            obs, state, r, done, info = nav.step(k, state, a, params)
            nom = SYSTEM.nominal_model(state, a, params)
            return (obs, state), (obs, state, r, done, info, SYSTEM.error_state(state, params), nom)

        return (obs, state), jax.lax.scan(body, (obs, state), jax.random.split(k1, steps))[1]

    return jax.device_get(run(key))


def _settle(params, seeds=4, steps=100):
    """The base controller alone on the plant (noise on) for ``steps`` steps from ``seeds`` resets:
    the error-state ratio ``||e_T|| / ||e_0||`` and every active agent's final distance to its goal."""

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        obs, state = nav.reset(k0, params, params.max_agents)

        def body(c, k):
            obs, state = c
            obs, state, *_ = nav.step(k, state, obs.u_base, params)
            return (obs, state), None

        (_, end), _ = jax.lax.scan(body, (obs, state), jax.random.split(k1, steps))
        e = lambda s: jnp.linalg.norm(SYSTEM.error_state(s, params))  # noqa: E731
        return e(end) / e(state), jnp.linalg.norm(end.agent_pos - end.goal_pos, axis=-1)

    return jax.device_get(jax.vmap(run)(jax.random.split(jax.random.PRNGKey(5), seeds)))


def test_zero_gain_changes_nothing():
    """``base_integral_gain = 0``: no integrator (``z`` stays exactly 0), ``u_base`` is bit for bit
    the proportional ``g - p``, the error state under wind is about the displaced equilibrium as
    without the field, and an explicit 0 is the default, bit for bit (the episode against the
    committed code was compared when the field was added)."""
    for extra in ({}, dict(link_drop_prob=0.3, nominal_mass=1.3), dict(wind_force=0.5, wind_fraction=0.5)):
        base = nav.EnvParams(**SMALL, **extra)
        zero = dataclasses.replace(base, base_integral_gain=0)
        assert not base.has_integral and not zero.has_integral
        a = _rollout(base, jax.random.PRNGKey(3), 3, 8)
        b = _rollout(zero, jax.random.PRNGKey(3), 3, 8)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
        (obs0, s0), (obs_t, s_t, *_, e_t, nom_t) = a
        for z in (s0.integral, s_t.integral, nom_t.integral):
            assert not np.any(z)
        u = np.where(s_t.agent_mask[..., None], s_t.goal_pos - s_t.agent_pos, 0.0)
        assert obs_t.u_base.tobytes() == u.astype(obs_t.u_base.dtype).tobytes()
        if base.has_wind:
            eq = jax.vmap(lambda s: nav.wind_equilibrium(base, s))(s_t)
            d = np.concatenate([s_t.agent_pos - s_t.goal_pos - eq, s_t.agent_vel], -1) * s_t.agent_mask[..., None]
            np.testing.assert_array_equal(e_t, d)


def test_the_integrator_matches_an_independent_implementation():
    """One agent, no obstacles, random actions and injected disturbances: ``z_t = z_{t-1} +
    (g - p_{t-1}) dt`` from the state before the step, ``u_base = (g - p_t) + k_i z_t``; the
    nominal model updates ``z`` exactly as the plant."""
    params = nav.EnvParams(max_agents=1, num_obstacles=0, base_integral_gain=0.4, wind_force=0.7)
    goal = np.array([-0.4, 0.5])
    obs, state = nav.reset_to(params, [[0.3, -0.2]], [goal], np.zeros((0, 2)), key=jax.random.PRNGKey(7))
    np.testing.assert_array_equal(state.integral, 0.0)
    np.testing.assert_allclose(obs.u_base[0], goal - [0.3, -0.2], atol=1e-6)
    ka, kw = jax.random.split(jax.random.PRNGKey(1))
    actions = np.asarray(jax.random.uniform(ka, (6, 1, 2), minval=-1.0, maxval=1.0))
    noise = np.asarray(0.05 * jax.random.normal(kw, (6, 1, 4)))
    step = jax.jit(lambda s, a, w: nav.step(jax.random.PRNGKey(0), s, a, params, disturbance=w))
    nominal = jax.jit(lambda s, a: SYSTEM.nominal_model(s, a, params))
    z = np.zeros(2)
    for a, w in zip(actions, noise, strict=True):
        p = np.asarray(state.agent_pos[0], np.float64)
        z = z + (goal - p) * params.dt
        predicted = nominal(state, a)
        obs, state, *_ = step(state, a, w)
        np.testing.assert_allclose(state.integral[0], z, atol=1e-6)
        np.testing.assert_array_equal(predicted.integral, state.integral)
        u = goal - np.asarray(state.agent_pos[0], np.float64) + params.base_integral_gain * z
        np.testing.assert_allclose(obs.u_base[0], u, atol=1e-6)
    assert np.abs(z).min() > 1e-3


def test_padded_slots_keep_a_zero_integrator():
    params = nav.EnvParams(**SMALL, base_integral_gain=KI)
    _, (obs_t, s_t, *_) = _rollout(params, jax.random.PRNGKey(2), 2, 5)
    assert np.all(s_t.integral[:, 2:] == 0) and np.all(obs_t.u_base[:, 2:] == 0)
    assert np.abs(s_t.integral[:, :2]).max() > 0


def test_disturbance_with_integral_action():
    """``w_t = d(x_t) - d(f_nom(x_{t-1}, u_{t-1}))`` and ``obs.u_base = base_controller(state)`` with
    the gain on, with wind and model mismatch."""
    for extra in ({}, dict(wind_force=0.6, wind_fraction=0.5, wind_start=1, nominal_mass=1.2)):
        params = nav.EnvParams(**SMALL, base_integral_gain=KI, **extra)
        check_disturbance(SYSTEM, params, jax.random.PRNGKey(1), 4, steps=4)


def test_integral_action_rejects_the_wind():
    """The base controller alone under a constant push: with integral action every agent reaches
    its goal (distance < 0.05 at step 100, the error state, about the goal, below 5% of its start);
    without it the agents stay at the offset ``F / sensitivity = 0.1``."""
    wind = dict(max_agents=3, num_obstacles=0, wind_force=0.5)
    ratio, dist = _settle(nav.EnvParams(**wind, base_integral_gain=KI))
    assert np.all(dist < 0.05), dist
    assert np.all(ratio < 0.05), ratio
    _, dist0 = _settle(nav.EnvParams(**wind))
    np.testing.assert_allclose(dist0, 0.1, atol=2e-3)


def test_error_state_is_about_the_goal_with_integral_action():
    params = nav.EnvParams(**SMALL, base_integral_gain=KI, wind_force=0.8)
    _, (_, s_t, *_, e_t, _) = _rollout(params, jax.random.PRNGKey(4), 3, 4)
    d = np.concatenate([s_t.agent_pos - s_t.goal_pos, s_t.agent_vel], -1) * s_t.agent_mask[..., None]
    np.testing.assert_array_equal(e_t, d)


def test_conformance_with_integral_action():
    params = nav.EnvParams(**SMALL, base_integral_gain=KI, wind_force=0.5, wind_fraction=0.5, wind_start=2)
    check_conformance(SYSTEM, params, sizes=(1, 3, 4))


def test_a_sweep_over_the_gain_is_one_program():
    """``base_integral_gain`` is a leaf: a vmapped sweep (0 among its values) matches the runs one by
    one, the error state included (about the displaced equilibrium where the gain is 0)."""
    ps = [nav.EnvParams(**SMALL, wind_force=0.8, base_integral_gain=k) for k in (0.0, KI)]
    stacked = jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *ps)

    def run(params):
        obs, state = nav.reset(jax.random.PRNGKey(4), params, 3)
        for k in jax.random.split(jax.random.PRNGKey(5), 3):
            obs, state, *_ = nav.step(k, state, obs.u_base, params)
        return state.agent_pos, state.integral, obs.u_base, obs.disturbance, SYSTEM.error_state(state, params)

    swept = jax.device_get(jax.jit(jax.vmap(run))(stacked))
    for i, p in enumerate(ps):
        one = jax.device_get(jax.jit(lambda p=p: run(p))())
        for j, (x, y) in enumerate(zip(swept, one, strict=True)):
            if j == 1 and not p.has_integral:
                continue  # a traced gain integrates z even where it is 0 (unused then); a concrete 0 does not
            np.testing.assert_allclose(x[i], y, atol=1e-6)


def test_bad_gains_are_refused_by_name():
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="EnvParams.base_integral_gain "):
            nav.EnvParams(base_integral_gain=bad)
    params = nav.EnvParams(base_integral_gain=KI)
    assert SYSTEM.params_from_dict(dataclasses.asdict(params)) == params  # config.json round trip
