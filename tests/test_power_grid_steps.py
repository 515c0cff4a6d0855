"""Sustained disturbances of the power grid, unknown to its model: a power step (load or
generation) at a random bus and time, and a generator trip. The plant's dynamics against SciPy's
DOP853 integration of the swing equations with the step; the droop-controlled plant's new
equilibrium (the error state's reference) is one; the reconstructed disturbance stays on; the base
controller alone settles; and without the scenario every episode is as before."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from envs import power_grid as pg
from envs.power_grid import PowerGridParams

reset_fn = jax.jit(pg.reset, static_argnums=(1, 2))


@pytest.mark.parametrize(
    "kw", [dict(power_step=0.4), dict(generator_trip=True), dict(power_step=0.2, num_line_trips=1)]
)
def test_the_step_acts_from_its_time_as_an_independent_integration_says(kw):
    """Eight control intervals with random u under the step against DOP853 at rtol 1e-12 of the
    swing equations with ``P + dP`` from the step's time on (x64): within 1e-6."""
    n, slots, steps = 6, 8, 8
    with jax.enable_x64(True):
        params = PowerGridParams(max_agents=slots, step_window=(2, 5), disturbance_std=0.0, **kw)
        _, s = reset_fn(jax.random.PRNGKey(11), params, n)
        g = jax.device_get(s.grid)
        b, m, d, p, dp = g.b[:n, :n], g.inertia[:n], g.damping[:n], g.power[:n], g.power_step[:n]
        t_step = int(g.step_time)
        assert 2 <= t_step <= 5 and np.abs(dp).max() > 0 and not np.asarray(g.power_step)[n:].any()
        if kw == dict(generator_trip=True):  # one generator's power is lost, whole
            j = int(np.argmin(dp))
            assert p[j] > 0 and np.isclose(dp[j], -p[j]) and np.count_nonzero(dp) == 1
        us = np.zeros((steps, slots, 1))
        us[:, :n, 0] = np.random.default_rng(0).normal(0, 0.3, (steps, n))

        def scan(s, u):
            _, s1, _, _, _ = pg.step(jax.random.PRNGKey(0), s, u, params)
            return s1, (s1.delta, s1.omega)

        deltas, omegas = jax.device_get(jax.jit(lambda s: jax.lax.scan(scan, s, us)[1])(s))

    def rhs(_, x, u, power):
        dl, om = x[:n], x[n:]
        flows = (b * np.sin(dl[:, None] - dl[None, :])).sum(axis=1)
        return np.concatenate([om, (power - d * om - flows + u) / m])

    x = np.concatenate([np.asarray(s.delta)[:n], np.asarray(s.omega)[:n]])
    for k in range(steps):
        power = p + (dp if k >= t_step else 0.0)
        x = solve_ivp(rhs, (0.0, params.dt), x, args=(us[k, :n, 0], power), method="DOP853", rtol=1e-12, atol=1e-12).y[
            :, -1
        ]
        np.testing.assert_allclose(deltas[k, :n], x[:n], atol=1e-6, rtol=0)
        np.testing.assert_allclose(omegas[k, :n], x[n:], atol=1e-6, rtol=0)


def test_the_error_states_reference_is_the_droop_equilibrium_after_the_step():
    """At ``(delta_after, omega_after)`` the droop-controlled plant with the step is at rest (every
    bus turning at ``omega_after``): its accelerations are zero, and one step leaves the error state
    at zero while the model's residual stays on."""
    params = PowerGridParams(power_step=0.5, generator_trip=True, step_window=(0, 0), disturbance_std=0.0)
    _, s = reset_fn(jax.random.PRNGKey(2), params, 10)
    g = s.grid
    k = pg.droop_gains(g, params, s.agent_mask)
    accel = pg.swing(
        g.delta_after,
        jnp.full((10,), g.omega_after),
        -k * g.omega_after,
        g.b,
        g.inertia,
        g.damping,
        g.power + g.power_step,
    )[1]
    assert float(jnp.abs(accel).max()) < 1e-4 and float(g.eq_residual) < 1e-5
    # the total power lost is carried by droop and damping: omega_after = sum dP / sum (D + k)
    np.testing.assert_allclose(float(g.omega_after), float(g.power_step.sum() / (g.damping + k).sum()), rtol=1e-5)
    at_rest = s.replace(delta=g.delta_after, omega=jnp.full((10,), g.omega_after), t=jnp.ones((), jnp.int32))
    _, s1, _, _, _ = jax.jit(pg.step, static_argnums=3)(
        jax.random.PRNGKey(0), at_rest, pg.base_controller(at_rest, params), params
    )
    np.testing.assert_allclose(np.asarray(pg.error_state(s1)), 0.0, atol=2e-4)
    assert float(jnp.abs(s1.disturbance).max()) > 1e-2  # the model, which knows no step, is surprised


def test_droop_alone_settles_after_a_step_and_the_residual_does_not_decay():
    params = PowerGridParams(power_step=0.3, generator_trip=True, episode_length=80)

    @jax.jit
    def episode(key):
        _, s = pg.reset(jax.random.split(key)[0], params, 10)
        e0 = jnp.linalg.norm(pg.error_state(s))

        def body(s, k):
            _, s, _, _, _ = pg.step(k, s, pg.base_controller(s, params), params)
            return s, (jnp.linalg.norm(pg.error_state(s)), jnp.linalg.norm(s.disturbance))

        _, (e, w) = jax.lax.scan(body, s, jax.random.split(key, 80))
        return e[-1] / e0, w[-1]

    ratio, w_end = jax.device_get(jax.vmap(episode)(jax.random.split(jax.random.PRNGKey(0), 16)))
    assert np.all(ratio < 0.05), ratio
    assert np.all(w_end > 1e-2), w_end  # w is not in l_p: Corollary 1's hypothesis fails, and droop does not care


def test_without_a_step_every_episode_is_as_before():
    """The step's stream is a key of its own: with ``power_step = 0`` and no generator trip, changing
    the step's window changes nothing, and the grid carries no step."""
    base = PowerGridParams()
    other = PowerGridParams(step_window=(3, 7))
    k = jax.random.PRNGKey(5)
    (o1, s1), (o2, s2) = reset_fn(k, base, 10), reset_fn(k, other, 10)
    jax.tree.map(np.testing.assert_array_equal, (o1, s1), (o2, s2))
    assert not np.asarray(s1.grid.power_step).any() and int(s1.grid.step_time) == pg.NEVER
    assert base.nominal_is_plant and not PowerGridParams(power_step=0.1).nominal_is_plant


@pytest.mark.parametrize(
    "kw,field",
    [
        (dict(power_step=-0.1), "power_step"),
        (dict(step_window=(5, 2)), "step_window"),
        (dict(generator_trip=1), "generator_trip"),
    ],
)
def test_bad_scenarios_are_refused_by_name(kw, field):
    with pytest.raises(ValueError, match=f"PowerGridParams.{field}"):
        PowerGridParams(**kw)


def test_breaker_telemetry_puts_the_trip_in_the_model():
    """With the breakers' positions read, the model's lines are the plant's and its equilibrium the
    plant's after the trip: the reconstructed disturbance is the injected noise alone (in l_p), the
    protocol's reconstruction check passes, and the episode starts where it starts without."""
    from mad_gnn.conformance import check_disturbance

    blind = PowerGridParams(max_agents=6, num_line_trips=1, episode_length=6, substeps=4)
    known = blind.replace(breaker_telemetry=True)
    assert known.nominal_is_plant and not blind.nominal_is_plant
    k = jax.random.PRNGKey(4)
    (_, s_blind), (obs, s_known) = reset_fn(k, blind, 6), reset_fn(k, known, 6)
    np.testing.assert_array_equal(np.asarray(s_blind.delta), np.asarray(s_known.delta))
    assert np.asarray(s_known.grid.tripped).any()
    np.testing.assert_allclose(
        np.asarray(obs.disturbance)[:, 0], np.asarray(s_known.delta - s_known.grid.delta_eq), atol=1e-6
    )  # w_0: the start's deviation from the plant's (known) equilibrium
    check_disturbance(pg.PowerGrid(), known, jax.random.PRNGKey(1), 6)
    quiet = known.replace(disturbance_std=0.0)
    at_eq = s_known.replace(delta=s_known.grid.delta_eq, omega=jnp.zeros(6))
    _, s1, _, _, _ = jax.jit(pg.step, static_argnums=3)(jax.random.PRNGKey(0), at_eq, jnp.zeros((6, 1)), quiet)
    np.testing.assert_allclose(np.asarray(s1.disturbance), 0.0, atol=1e-6)  # the model expected the rest
