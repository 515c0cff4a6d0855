"""The power grid's reference controllers (``PowerGrid.reference_controllers``). The monotone
per-bus one (Cui et al. 2022, ``envs.monotone``): for every parameter value its ``phi`` is
increasing and zero at zero (the hypothesis of their stability argument, so ``u_i = phi(-k_i
omega_i)`` is a monotone frequency feedback), it starts as droop, and its fit through the swing
dynamics lowers the cost it is fitted on. Both, run through ``mad_gnn.rollout.rollout``, are zero
in padded slots; the LQR acts ``u = -K e`` on the observed error, the monotone ``phi(u_base)``."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import monotone
from envs import power_grid as pg
from mad_gnn.rollout import NO_POLICY, rollout

SYSTEM = pg.PowerGrid()


def random_phi(key, scale=1.0):
    k1, k2 = jax.random.split(key)
    init = monotone.init()
    return {
        "slope": scale * jax.random.normal(k1, init["slope"].shape),
        "gap": scale * jax.random.normal(k2, init["gap"].shape),
    }


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 30.0))
def test_phi_is_increasing_and_zero_at_zero_for_any_parameters(seed, scale):
    params = random_phi(jax.random.PRNGKey(seed), scale)
    z = jnp.linspace(-3.0, 3.0, 2001)
    phi = np.asarray(monotone.phi(params, z), np.float64)
    assert float(monotone.phi(params, jnp.zeros(()))) == 0.0
    assert np.all(np.diff(phi) >= 0.0)
    assert np.all(phi[z < 0] <= 0.0) and np.all(phi[z > 0] >= 0.0)


def test_the_initial_phi_is_droop_near_zero():
    z = jnp.linspace(-0.04, 0.04, 81)  # below the first thresholds past 0 (0.05 apart)
    np.testing.assert_allclose(monotone.phi(monotone.init(), z), z, rtol=1e-5, atol=1e-7)


def test_fitting_through_the_dynamics_lowers_its_cost():
    env = pg.PowerGridParams(max_agents=3, episode_length=10, substeps=4)
    params, costs = monotone.fit(SYSTEM, jax.random.PRNGKey(0), env, 3, steps=12, batch=4, lr=0.05)
    assert len(costs) == 12 and np.all(np.isfinite(costs))
    assert np.mean(costs[-4:]) < np.mean(costs[:4])
    s, b = monotone.shape(params)
    assert np.all(np.asarray(s) >= 0) and np.all(np.asarray(b) >= 0) and np.all(np.asarray(b)[:, 0] == 0)


def test_the_grid_offers_lqr_and_monotone(monkeypatch):
    refs = SYSTEM.reference_controllers()
    assert list(refs) == ["lqr", "monotone"] and all(r.description for r in refs.values())
    assert refs["lqr"].fit is None
    calls = []
    monkeypatch.setattr(monotone, "fit", lambda *a, **k: (calls.append((a, k)), ("phi", [1.0]))[1])
    env, key = pg.PowerGridParams(), jax.random.PRNGKey(3)
    assert refs["monotone"].fit(key, env, 7) == "phi"  # envs.monotone.fit at its defaults, on the grid
    assert calls == [((SYSTEM, key, env, 7), {})]
    assert refs["monotone"].setup("phi", None, env) == "phi"


def test_reference_controllers_through_rollout_are_zero_in_padded_slots_and_act_as_before():
    env = pg.PowerGridParams(max_agents=5, episode_length=6, substeps=4)
    n = 4  # slot 4 padded
    refs = SYSTEM.reference_controllers()
    phi = random_phi(jax.random.PRNGKey(1))

    @jax.jit
    def go(key):
        start = SYSTEM.reset(jax.random.split(key)[0], env, n)[1]  # rollout's reset
        out = {}
        for name, fitted in (("lqr", None), ("monotone", phi)):
            ref = refs[name]
            ctrl = ref.setup(fitted, start, env)
            traj, _ = rollout(
                SYSTEM, env, NO_POLICY, {}, key, n, controller=lambda s: ref.act(ctrl, s, env), extra=lambda s, o: s
            )
            states = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b[:-1]]), start, traj.extra)  # x_0..x_{T-1}
            out[name] = (traj, jax.vmap(lambda s: ref.act(ctrl, s, env))(states), ctrl)
        return out

    out = go(jax.random.PRNGKey(2))
    for name, (traj, raw, _) in out.items():
        assert raw.shape == (6, 5, 1) and traj.record.action.shape == (6, 5, 1)
        assert np.all(np.asarray(raw)[:, 4] == 0), name  # the controller itself, before rollout's mask
        assert np.all(np.asarray(traj.record.action)[:, 4] == 0), name
        assert np.abs(np.asarray(traj.record.action)[:, :4]).min() > 0, name  # every active bus acts
        np.testing.assert_allclose(traj.record.action, raw, rtol=1e-6, atol=1e-9)
    # the LQR: u = -K e on the observed error (the paper script's former lqr_act: obs.nodes[:, :2])
    traj, _, gain = out["lqr"]
    e = jnp.where(traj.obs.agent_mask[..., None], traj.obs.nodes[..., :2], 0.0)
    np.testing.assert_allclose(traj.record.action, -jnp.einsum("ijk,tjk->ti", gain, e)[..., None], rtol=1e-5, atol=1e-8)
    # the monotone controller: phi(u_base) at every active bus (its former monotone_act)
    traj, _, _ = out["monotone"]
    expect = jnp.where(traj.obs.agent_mask[..., None], monotone.phi(phi, traj.obs.u_base), 0.0)
    np.testing.assert_allclose(traj.record.action, expect, rtol=1e-6, atol=1e-9)
