"""Navigation's sustained disturbance: a constant push (wind) on some agents (``envs.navigation``,
``EnvParams.wind_force``/``wind_fraction``/``wind_start``)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import navigation as nav
from mad_gnn.conformance import check_conformance, check_disturbance

SYSTEM = nav.Navigation()
SMALL = dict(max_agents=4, num_obstacles=2, episode_length=6)  # tests/test_system_protocol.py's


def _rollout(params, key, num_agents, steps, scale=1.0):
    """Reset and ``steps`` steps with random actions around the base controller (times ``scale``), jitted."""

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        obs, state = nav.reset(k0, params, num_agents)

        def body(c, k):
            obs, state = c
            a = scale * (obs.u_base + jax.random.normal(k, (params.max_agents, 2)))
            obs, state, r, done, info = nav.step(k, state, a, params)
            e = SYSTEM.error_state(state, params)
            nom = SYSTEM.nominal_model(state, a, params)
            return (obs, state), (obs, state, r, done, info, e, nom.agent_pos, nom.agent_vel)

        return (obs, state), jax.lax.scan(body, (obs, state), jax.random.split(k1, steps))[1]

    return jax.device_get(run(key))


def _strip(out):
    (obs, state), traj = out
    obs_t, state_t, *rest = traj
    return (obs, state.replace(wind=None), obs_t, state_t.replace(wind=None), *rest)


def test_zero_wind_changes_nothing():
    """``wind_force = 0``: setting the fraction and the start changes nothing, bit for bit (the
    placements, the disturbance, the links, the model mismatch's reconstruction)."""
    for extra in ({}, dict(link_drop_prob=0.3, nominal_mass=1.3)):
        base = nav.EnvParams(**SMALL, **extra)
        windless = dataclasses.replace(base, wind_force=0.0, wind_fraction=0.5, wind_start=3)
        assert not windless.has_wind
        a = _strip(_rollout(base, jax.random.PRNGKey(3), 3, 8))
        b = _strip(_rollout(windless, jax.random.PRNGKey(3), 3, 8))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes()


def test_wind_is_drawn_on_its_own_stream():
    """The wind changes nothing of the placements; a share ``wind_fraction`` of the active agents is
    pushed along one unit direction, uniform in angle over episodes; padded slots are never pushed."""
    params = nav.EnvParams(max_agents=6, num_obstacles=2, wind_force=0.7, wind_fraction=0.5)
    reset = jax.jit(jax.vmap(lambda k, n: nav.reset(k, params, n)[1]))
    windless = jax.jit(jax.vmap(lambda k, n: nav.reset(k, nav.EnvParams(max_agents=6, num_obstacles=2), n)[1]))
    keys, sizes = jax.random.split(jax.random.PRNGKey(0), 256), jnp.arange(256, dtype=jnp.int32) % 6 + 1
    s, s0 = jax.device_get(reset(keys, sizes)), jax.device_get(windless(keys, sizes))
    for f in ("agent_pos", "goal_pos", "obstacle_pos"):
        np.testing.assert_array_equal(getattr(s, f), getattr(s0, f))
    norm = np.linalg.norm(s.wind, axis=-1)  # (B, A)
    pushed = norm > 0
    np.testing.assert_allclose(norm[pushed], 1.0, atol=1e-6)
    np.testing.assert_array_equal(pushed.sum(axis=1), np.floor(0.5 * np.asarray(sizes) + 0.5))
    assert not np.any(pushed & ~np.asarray(s.agent_mask))
    first = s.wind[np.arange(256), np.argmax(pushed, axis=1)]  # one direction per episode
    assert np.all(np.abs(s.wind - first[:, None] * pushed[..., None]) < 1e-7)
    assert np.linalg.norm(first.mean(axis=0)) < 0.2  # spread around the circle
    assert len({tuple(np.round(d, 4)) for d in first}) > 200


def test_dynamics_under_wind_match_an_independent_integration():
    """One agent, no obstacles, a fixed action sequence: the documented update with the push,
    ``v <- clip(v (1 - damping) + (sensitivity u + F [t >= wind_start]) / mass dt)``, ``p <- p + v dt``."""
    params = nav.EnvParams(
        max_agents=1, num_obstacles=0, wind_force=1.5, wind_start=3, mass=1.3, damping=0.2, max_speed=0.9
    )
    obs, state = nav.reset_to(params, [[0.3, -0.2]], [[-0.4, 0.5]], np.zeros((0, 2)), key=jax.random.PRNGKey(7))
    direction = np.asarray(state.wind[0], np.float64)
    np.testing.assert_allclose(np.linalg.norm(direction), 1.0, atol=1e-6)
    actions = np.array(jax.random.uniform(jax.random.PRNGKey(1), (20, 1, 2), minval=-1.0, maxval=1.0))
    actions[8:11] *= 4.0  # the speed clip acts
    step = jax.jit(lambda s, a: nav.step(jax.random.PRNGKey(0), s, a, params, disturbance=jnp.zeros((1, 4))))
    p, v = np.array([0.3, -0.2]), np.zeros(2)
    clipped = 0
    for t, a in enumerate(actions):
        force = params.sensitivity * a[0] + (params.wind_force * direction if t >= params.wind_start else 0.0)
        v = v * (1 - params.damping) + force / params.mass * params.dt
        speed = np.linalg.norm(v)
        clipped += speed > params.max_speed
        v = v / speed * params.max_speed if speed > params.max_speed else v
        p = p + v * params.dt
        obs, state, *_ = step(state, a)
        np.testing.assert_allclose(state.agent_pos[0], p, atol=1e-5)
        np.testing.assert_allclose(state.agent_vel[0], v, atol=1e-5)
    assert clipped > 0


def test_the_disturbance_carries_the_push_residual():
    """``w_t = d(x_t) - d(f_nom(x_{t-1}, u_{t-1}))`` holds under wind (with and without model
    mismatch), and without noise w is the push's constant residual on the pushed agents,
    ``[F dt^2 / m, F dt / m]``, from ``wind_start`` on, and 0 on the others."""
    wind = dict(wind_force=0.6, wind_fraction=0.5, wind_start=2)
    for extra in ({}, dict(nominal_mass=1.2, nominal_sensitivity=4.0)):
        params = nav.EnvParams(**SMALL, **wind, **extra)
        check_disturbance(SYSTEM, params, jax.random.PRNGKey(1), 4, steps=4)
    params = nav.EnvParams(max_agents=4, num_obstacles=0, disturbance_std=0.0, **wind)
    _, (obs_t, state_t, *_) = _rollout(params, jax.random.PRNGKey(2), 4, 6, scale=0.1)  # slow: no speed clipped
    direction = np.asarray(state_t.wind[0])  # (A, 2)
    pushed = np.linalg.norm(direction, axis=-1) > 0
    assert pushed.sum() == 2
    acc = params.wind_force / params.mass * direction
    expected = np.concatenate([acc * params.dt**2, acc * params.dt], axis=-1)  # (A, 4)
    w = np.asarray(obs_t.disturbance)  # (T, A, 4); step k leaves the state at t = k + 1
    speed = np.linalg.norm(state_t.agent_vel, axis=-1)
    assert speed.max() < params.max_speed / 2  # the plant's nor the model's speed is clipped
    np.testing.assert_allclose(w[:2], 0.0, atol=1e-6)  # t = 0, 1 < wind_start: calm
    np.testing.assert_allclose(w[2:], np.broadcast_to(expected, w[2:].shape), atol=1e-5)
    assert np.abs(w[2:, pushed]).max() > 1e-3


@pytest.mark.parametrize("fraction, start", [(1.0, 0), (1.0, 10), (0.5, 0)])
def test_base_controller_settles_at_the_displaced_equilibrium(fraction, start):
    """The base controller alone on the plant (noise on) brings the error state, about the plant's
    equilibrium ``g + F / sensitivity``, below 5% of its start within 100 steps; the distance to the
    goal does not go to 0, it goes to the offset ``F / sensitivity`` on the pushed agents."""
    params = nav.EnvParams(max_agents=3, num_obstacles=0, wind_force=1.0, wind_fraction=fraction, wind_start=start)
    offset = params.wind_force / params.sensitivity

    @jax.jit
    def run(key):
        obs, state = nav.reset(key, params, 3)

        def body(c, k):
            obs, state = c
            obs, state, *_ = nav.step(k, state, obs.u_base, params)
            return (obs, state), None

        (_, end), _ = jax.lax.scan(body, (obs, state), jax.random.split(key, 100))
        e = lambda s: jnp.linalg.norm(SYSTEM.error_state(s, params))  # noqa: E731
        return e(state), e(end), jnp.linalg.norm(end.agent_pos - end.goal_pos, axis=-1), end.wind

    e0, e1, dist, wind = jax.device_get(jax.vmap(run)(jax.random.split(jax.random.PRNGKey(5), 4)))
    assert np.all(e1 / e0 < 0.05), e1 / e0
    pushed = np.linalg.norm(wind, axis=-1) > 0
    np.testing.assert_allclose(dist[pushed], offset, atol=1e-3)
    np.testing.assert_allclose(dist[~pushed], 0.0, atol=1e-3)
    assert pushed.any() and dist.max() > 0.1 > params.goal_threshold  # the offset is real


def test_conformance_with_wind():
    params = nav.EnvParams(**SMALL, wind_force=0.5, wind_fraction=0.5, wind_start=2)
    check_conformance(SYSTEM, params, sizes=(1, 3, 4))


def test_a_sweep_over_the_wind_is_one_program():
    """``wind_force`` is a leaf: a vmapped sweep matches the runs one by one (to rounding)."""
    ps = [nav.EnvParams(**SMALL, wind_force=f) for f in (0.0, 0.8)]
    stacked = jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *ps)

    def run(params):
        obs, state = nav.reset(jax.random.PRNGKey(4), params, 3)
        obs, state, r, *_ = nav.step(jax.random.PRNGKey(5), state, obs.u_base, params)
        return state.agent_pos, obs.disturbance, SYSTEM.error_state(state, params)

    swept = jax.device_get(jax.jit(jax.vmap(run))(stacked))
    for i, p in enumerate(ps):
        for x, y in zip(swept, jax.device_get(jax.jit(lambda: run(p))()), strict=True):
            np.testing.assert_allclose(x[i], y, atol=1e-6)


def test_bad_wind_fields_are_refused_by_name():
    for kw, name in (
        (dict(wind_force=-1.0), "wind_force"),
        (dict(wind_force=float("nan")), "wind_force"),
        (dict(wind_fraction=1.5), "wind_fraction"),
        (dict(wind_start=-1), "wind_start"),
        (dict(wind_start=1.5), "wind_start"),
        (dict(wind_start=True), "wind_start"),
        (dict(wind_force=1.0, sensitivity=0.0), "wind_force"),
    ):
        with pytest.raises(ValueError, match=f"EnvParams.{name} "):
            nav.EnvParams(**kw)
    params = nav.EnvParams(max_agents=1, num_obstacles=0, wind_force=1.0)
    with pytest.raises(ValueError, match="key is needed to draw the wind"):
        nav.reset_to(params, [[0.0, 0.0]], [[0.5, 0.0]], np.zeros((0, 2)))
    again = SYSTEM.params_from_dict(dataclasses.asdict(params))  # config.json round trip
    assert again == params
