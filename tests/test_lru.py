"""LRU and stable SSM: parameterisation, initialisation, the policy's step (``state_update`` then the
readout) vs an associative scan with resets (``tests/helpers_reference.py``), zero preservation and
the gain bound."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mad_gnn.lru import (
    LRU,
    StableSSM,
    lambda_from,
    lambda_modulus,
    lru_gain_bound,
    lru_hinf_bound,
    lru_max_modulus,
    ssm_gain_bound,
    ssm_hinf_gain_bound,
)
from tests import helpers_reference as ref

# Tests run small programs: XLA's backend optimisation level 0 halves compile time.
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
HYP = dict(max_examples=25, deadline=None, derandomize=True)
T, B, D_IN = 24, 3, 5


@pytest.fixture(scope="module")
def ssm():
    model = StableSSM(state_dim=16, lru_out=8, hidden=12, out_dim=2)
    params = ref.init(model, jax.random.PRNGKey(0), jnp.zeros((T, B, D_IN)))

    @fast_jit
    def stepwise(p, z, resets, xi0):
        def body(xi, inp):
            z_t, r_t = inp
            xi = jnp.where(r_t, jnp.zeros_like(xi), xi)
            xi, y = ref.step(model, p, xi, z_t)
            return xi, (xi, y)

        return jax.lax.scan(body, xi0, (z, resets))[1]

    raw = lambda p, z, resets, xi0: ref.sequence(model, p, z, resets, xi0)
    scan = fast_jit(raw)
    scan.raw = raw
    return model, params, stepwise, scan


@settings(**HYP)
@given(nu=st.floats(-60.0, 10.0), theta=st.floats(-30.0, 5.0))
def test_eigenvalues_strictly_inside_unit_circle(nu, theta):
    lam = lambda_from(jnp.float32(nu), jnp.float32(theta))
    assert lam.dtype == jnp.complex64
    assert float(jnp.abs(lam)) < 1.0
    assert float(lambda_modulus(jnp.float32(nu))) < 1.0


def test_initialisation_ranges():
    model = LRU(state_dim=4096, out_dim=2)
    p = ref.init(model, jax.random.PRNGKey(3), jnp.zeros((1, 3)))["params"]
    lam = lambda_from(p["nu"], p["theta"])
    mod_sq = np.abs(np.asarray(lam)) ** 2
    assert mod_sq.min() >= 0.85**2 - 1e-6 and mod_sq.max() <= 0.9**2 + 1e-6
    # |lambda|^2 is uniform on [0.85^2, 0.9^2]
    assert abs(mod_sq.mean() - (0.85**2 + 0.9**2) / 2) < 2e-3
    phase = np.exp(np.asarray(p["theta"]))
    assert phase.min() >= 0 and phase.max() <= 2 * math.pi + 1e-5 and phase.mean() == pytest.approx(math.pi, rel=0.05)
    np.testing.assert_allclose(np.exp(p["gamma_log"]), np.sqrt(1 - mod_sq), rtol=1e-4)


@settings(**HYP)
@given(seed=st.integers(0, 2**31 - 1), use_xi0=st.booleans())
def test_step_and_associative_scan_agree_with_resets(ssm, seed, use_xi0):
    model, params, stepwise, scan = ssm
    rng = np.random.default_rng(seed)
    z = jnp.asarray(rng.normal(size=(T, B, D_IN)), jnp.float32)
    resets = jnp.asarray(rng.random(T) < 0.2)
    xi0 = jnp.asarray(rng.normal(size=(B, 16)) + 1j * rng.normal(size=(B, 16)), jnp.complex64)
    if not use_xi0:
        xi0 = jnp.zeros_like(xi0)
    xi_s, y_s = stepwise(params, z, resets, xi0)
    xi_p, y_p = scan(params, z, resets, xi0)
    assert xi_p.dtype == jnp.complex64
    np.testing.assert_allclose(xi_p, xi_s, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(y_p, y_s, atol=1e-5, rtol=1e-5)


def test_reset_restarts_the_state(ssm):
    model, params, stepwise, scan = ssm
    z = jax.random.normal(jax.random.PRNGKey(1), (T, B, D_IN))
    resets = jnp.zeros(T, bool).at[10].set(True)
    _, y = scan(params, z, resets, jnp.zeros((B, 16), jnp.complex64))
    _, y_tail = scan(params, z[10:], None, None)
    np.testing.assert_allclose(y[10:], y_tail, atol=1e-5)


def test_zero_input_gives_exactly_zero(ssm):
    model, params, stepwise, scan = ssm
    big = jax.tree_util.tree_map(lambda p: 50.0 * p, params)
    for p in (params, big):
        xi, y = scan(p, jnp.zeros((T, B, D_IN)), None, None)
        assert (np.asarray(y) == 0).all() and (np.asarray(xi) == 0).all()
        xi, y = stepwise(p, jnp.zeros((T, B, D_IN)), jnp.zeros(T, bool), jnp.zeros((B, 16), jnp.complex64))
        assert (np.asarray(y) == 0).all()


def test_free_state_decays_geometrically(ssm):
    model, params, stepwise, scan = ssm
    z = jnp.zeros((T, B, D_IN))
    xi0 = jax.random.normal(jax.random.PRNGKey(2), (B, 16)).astype(jnp.complex64)
    xi, _ = scan(params, z, None, xi0)
    rho = float(lru_max_modulus(params["params"]["lru"]))
    norms = np.linalg.norm(np.asarray(xi), axis=-1)
    n0 = np.linalg.norm(np.asarray(xi0), axis=-1)
    for t in range(T):
        assert (norms[t] <= rho ** (t + 1) * n0 * (1 + 1e-5)).all()


@settings(**HYP)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1.0, 3.0]), near_one=st.booleans())
def test_gain_bound_holds(ssm, seed, scale, near_one):
    model, params, stepwise, scan = ssm
    p = jax.tree_util.tree_map(lambda x: x * scale, params)
    if near_one:  # |lambda| = 0.99
        p["params"]["lru"]["nu"] = jnp.full_like(p["params"]["lru"]["nu"], math.log(-math.log(0.99)))
    rng = np.random.default_rng(seed)
    z = jnp.asarray(rng.normal(size=(T, B, D_IN)) * rng.random((T, 1, 1)), jnp.float32)
    xi, y = scan(p, z, None, None)
    g_ssm = float(ssm_gain_bound(p["params"]))
    assert float(jnp.linalg.norm(y)) <= g_ssm * float(jnp.linalg.norm(z)) * (1 + 1e-5)
    # and the LRU part alone
    lru = LRU(16, 8)
    _, y_lru = ref.sequence(lru, {"params": p["params"]["lru"]}, z)
    assert float(jnp.linalg.norm(y_lru)) <= float(lru_gain_bound(p["params"]["lru"])) * float(jnp.linalg.norm(z)) * (
        1 + 1e-5
    )


def real_realisation_peak(lru_params, points=20001):
    """``max_w ||G(w)||_2`` of the LRU as a real state-space system ``x' = A x + B z``, ``y = C x + D z``
    (``x = [Re xi, Im xi]``), on a fine frequency grid: an independent check of ``lru_hinf_bound``."""
    p = jax.tree.map(np.asarray, lru_params)
    lam = np.asarray(lambda_from(p["nu"], p["theta"]), np.complex128)
    gamma = np.exp(p["gamma_log"].astype(np.float64))
    n = lam.shape[0]
    a = np.block([[np.diag(lam.real), -np.diag(lam.imag)], [np.diag(lam.imag), np.diag(lam.real)]])
    b = np.concatenate([gamma[:, None] * p["B_re"]["kernel"].T, gamma[:, None] * p["B_im"]["kernel"].T])
    c = np.concatenate([p["C_re"], -p["C_im"]], axis=1)
    d = p["D"]["kernel"].T
    # xi_t = Lambda xi_{t-1} + Gamma B z_t: y_t = C A (qI - A)^-1 ... written as y = C (I - A q^-1)^-1 B z + D z
    peak = 0.0
    for w in np.linspace(0, np.pi, points):
        g = c @ np.linalg.solve(np.eye(2 * n) - a * np.exp(-1j * w), b) + d
        peak = max(peak, np.linalg.norm(g, 2))
    return peak


@settings(max_examples=4, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1.0, 3.0]), near_one=st.booleans())
def test_hinf_bound_holds_and_is_tight(ssm, seed, scale, near_one):
    """``lru_hinf_bound`` is at least the H-infinity norm of an independent real realisation (and the
    gain of random inputs), within 15% of it at |lambda| <= 0.9; ``ssm_hinf_gain_bound`` holds too."""
    model, params, stepwise, scan = ssm
    p = jax.tree_util.tree_map(lambda x: x * scale, params)
    if near_one:  # |lambda| = 0.99
        p["params"]["lru"]["nu"] = jnp.full_like(p["params"]["lru"]["nu"], math.log(-math.log(0.99)))
    lru_p = p["params"]["lru"]
    bound = float(lru_hinf_bound(lru_p))
    peak = real_realisation_peak(lru_p, points=2001 if near_one else 501)
    assert peak <= bound * (1 + 1e-5)
    if not near_one:
        assert bound <= 1.15 * peak
    rng = np.random.default_rng(seed)
    z = jnp.asarray(rng.normal(size=(T, B, D_IN)) * rng.random((T, 1, 1)), jnp.float32)
    _, y = scan(p, z, None, None)
    assert float(jnp.linalg.norm(y)) <= float(ssm_hinf_gain_bound(p["params"])) * float(jnp.linalg.norm(z)) * (1 + 1e-5)


def test_vmap_and_grad(ssm):
    model, params, stepwise, scan = ssm
    z = jax.random.normal(jax.random.PRNGKey(4), (2, T, B, D_IN))
    ys = fast_jit(jax.vmap(lambda z: scan.raw(params, z, None, None)[1]))(z)
    np.testing.assert_allclose(ys[1], scan(params, z[1], None, None)[1], atol=1e-5, rtol=1e-5)
    g = fast_jit(jax.grad(lambda p: jnp.sum(scan.raw(p, z[0], None, None)[1] ** 2)))(params)
    flat = jax.tree_util.tree_leaves(g)
    assert all(np.isfinite(np.asarray(x)).all() for x in flat)
    assert float(jnp.abs(g["params"]["lru"]["nu"]).sum()) > 0
