"""The grid's base controller with secondary control: distributed averaging integral (DAI) control,
``u_base,i = -k_i (omega_i + k_I z_i)``, ``z_i <- z_i + dt (omega_i - c (z_i - mean_{j ~ i} z_j))``.

The plant under it against SciPy's DOP853 integration of the swing equations with the controller
written out here; the equilibrium after a sustained power step (the error state's reference) is one
at zero frequency, with the step shared in proportion to the droop gains; the base controller alone
then settles with the frequency back at zero, where droop alone keeps its offset; the model carries
the controller's state exactly (no residual from it); and the conformance check accepts it.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from envs import power_grid as pg
from envs.power_grid import PowerGrid, PowerGridParams
from mad_gnn import conformance

reset_fn = jax.jit(pg.reset, static_argnums=(1, 2))
K_I = 0.5


def test_the_plant_under_dai_is_an_independent_integration():
    """Ten control intervals of the base controller alone under a step, against DOP853 (rtol 1e-12)
    with u held over each interval and z updated between them (x64): within 1e-6."""
    n, slots, steps = 6, 8, 10
    with jax.enable_x64(True):
        params = PowerGridParams(
            max_agents=slots, power_step=0.4, step_window=(2, 2), disturbance_std=0.0, base_integral_gain=K_I
        )
        _, s = reset_fn(jax.random.PRNGKey(5), params, n)

        def scan(s, _):
            _, s1, _, _, _ = pg.step(jax.random.PRNGKey(0), s, pg.base_controller(s, params), params)
            return s1, (s1.delta, s1.omega, s1.integral)

        deltas, omegas, zs = jax.device_get(jax.jit(lambda s: jax.lax.scan(scan, s, None, length=steps)[1])(s))
    g = jax.device_get(s.grid)
    b, m, d, p, dp = g.b[:n, :n], g.inertia[:n], g.damping[:n], g.power[:n], g.power_step[:n]
    k = params.droop * m
    a = (np.asarray(g.b_nom)[:n, :n] > 0).astype(float)
    walk = np.eye(n) - a / a.sum(1, keepdims=True)  # z_i - mean of its neighbours' z

    def rhs(_, x, u, power):
        dl, om = x[:n], x[n:]
        flows = (b * np.sin(dl[:, None] - dl[None, :])).sum(axis=1)
        return np.concatenate([om, (power - d * om - flows + u) / m])

    x = np.concatenate([np.asarray(s.delta)[:n], np.asarray(s.omega)[:n]])
    z = np.zeros(n)
    for t in range(steps):
        u = -k * (x[n:] + K_I * z)
        power = p + (dp if t >= 2 else 0.0)
        z = z + params.dt * (x[n:] - params.base_consensus_gain * walk @ z)
        x = solve_ivp(rhs, (0.0, params.dt), x, args=(u, power), method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        np.testing.assert_allclose(deltas[t, :n], x[:n], atol=1e-6, rtol=0)
        np.testing.assert_allclose(omegas[t, :n], x[n:], atol=1e-6, rtol=0)
        np.testing.assert_allclose(zs[t, :n], z, atol=1e-6, rtol=0)  # z integrates omega: its accuracy


def test_the_equilibrium_after_a_step_is_at_zero_frequency_and_shares_by_droop_gain():
    params = PowerGridParams(power_step=0.5, generator_trip=True, step_window=(0, 0), base_integral_gain=K_I)
    _, s = reset_fn(jax.random.PRNGKey(2), params, 10)
    g = s.grid
    k = pg.droop_gains(g, params, s.agent_mask)
    assert float(g.omega_after) == 0.0
    u_star = -k * g.power_step.sum() / k.sum()  # proportional sharing
    accel = pg.swing(g.delta_after, jnp.zeros(10), u_star, g.b, g.inertia, g.damping, g.power + g.power_step)[1]
    assert float(jnp.abs(accel).max()) < 1e-4 and float(g.eq_residual) < 1e-5


@pytest.mark.parametrize("scenario", [dict(power_step=0.3), dict(generator_trip=True)])
def test_dai_alone_brings_the_frequency_back_where_droop_keeps_an_offset(scenario):
    """100 episodes of 300 steps, the base controller alone. With DAI every error state ends below 5%
    of its initial norm (about the equilibrium at zero frequency) and every frequency below 5% of the
    offset droop alone leaves; droop alone settles at that offset."""
    base = PowerGridParams(episode_length=300, disturbance_std=0.0, **scenario)
    system = PowerGrid()

    def final(params, key):
        _, s = pg.reset(key, params, 10)

        def body(s, k):
            _, s, *_ = pg.step(k, s, pg.base_controller(s, params), params)
            return s, None

        e0 = jnp.linalg.norm(pg.error_state(s))
        s, _ = jax.lax.scan(body, s, jax.random.split(key, 300))
        return jnp.abs(s.omega).max(), jnp.linalg.norm(system.error_state(s, params)) / e0, s.grid.omega_after

    keys = jax.random.split(jax.random.PRNGKey(9), 100)
    run = lambda params: jax.device_get(jax.jit(jax.vmap(lambda k: final(params, k)))(keys))
    omega_dai, ratio_dai, after_dai = run(base.replace(base_integral_gain=K_I))
    omega_droop, ratio_droop, offset = run(base)
    assert (after_dai == 0).all() and (ratio_dai < 0.05).all()
    assert (omega_dai < 0.05 * np.abs(offset)).all()
    assert (ratio_droop < 0.05).all() and (np.abs(omega_droop - np.abs(offset)) < 0.05 * np.abs(offset)).all()


def test_the_model_carries_the_controllers_state_exactly():
    """An exact model with DAI: the reconstructed disturbance is the injected noise, the model's step
    updates z as the plant's, and the conformance check (base controller, nominal model) passes."""
    params = PowerGridParams(base_integral_gain=K_I, disturbance_std=0.0, init_impulse_std=0.3)
    system = PowerGrid()
    obs, s = reset_fn(jax.random.PRNGKey(3), params, 8)
    for _ in range(5):
        u = system.base_controller(s, params)
        nominal = system.nominal_model(s, u, params)
        obs, s, *_ = pg.step(jax.random.PRNGKey(0), s, u, params)
        np.testing.assert_array_equal(np.asarray(nominal.integral), np.asarray(s.integral))
        assert float(jnp.abs(obs.disturbance).max()) == 0.0
    assert float(jnp.abs(s.integral).max()) > 0
    conformance.check_base_controller(system, params, jax.random.PRNGKey(4), 8)


def test_bad_gains_name_their_field():
    with pytest.raises(ValueError, match="base_integral_gain"):
        PowerGridParams(base_integral_gain=-1.0)
    with pytest.raises(ValueError, match="base_consensus_gain"):
        PowerGridParams(base_consensus_gain=float("nan"))
