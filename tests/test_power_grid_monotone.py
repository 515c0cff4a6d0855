"""The monotone per-bus baseline of the power-grid results (Cui et al. 2022): for every parameter
value its ``phi`` is increasing and zero at zero (the hypothesis of their stability argument, so
``u_i = phi(-k_i omega_i)`` is a monotone frequency feedback), and its training through the swing
dynamics lowers the cost it is trained on."""
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import power_grid as pg
from experiments.paper import power_grid as R


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 30.0))
def test_phi_is_increasing_and_zero_at_zero_for_any_parameters(seed, scale):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    init = R.monotone_init()
    params = {"slope": scale * jax.random.normal(k1, init["slope"].shape),
              "gap": scale * jax.random.normal(k2, init["gap"].shape)}
    z = jnp.linspace(-3.0, 3.0, 2001)
    phi = np.asarray(R.monotone_phi(params, z), np.float64)
    assert float(R.monotone_phi(params, jnp.zeros(()))) == 0.0
    assert np.all(np.diff(phi) >= 0.0)
    assert np.all(phi[z < 0] <= 0.0) and np.all(phi[z > 0] >= 0.0)


def test_the_initial_phi_is_droop_near_zero():
    z = jnp.linspace(-0.04, 0.04, 81)  # below the first thresholds past 0 (0.05 apart)
    np.testing.assert_allclose(R.monotone_phi(R.monotone_init(), z), z, rtol=1e-5, atol=1e-7)


def test_training_through_the_dynamics_lowers_its_cost():
    env = pg.PowerGridParams(max_agents=3, episode_length=10, substeps=4)
    params, costs = R.train_monotone(env, n=3, steps=12, batch=4, lr=0.05, log=lambda _: None)
    assert np.all(np.isfinite(costs))
    assert np.mean(costs[-4:]) < np.mean(costs[:4])
    s, b = R.monotone_shape(params)
    assert np.all(np.asarray(s) >= 0) and np.all(np.asarray(b) >= 0) and np.all(np.asarray(b)[:, 0] == 0)
