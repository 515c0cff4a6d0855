"""Corollary 1 in practice: the MAD-GNN policy is stabilising for every parameter value.

Property tests (hypothesis) draw random and adversarial parameters (|lambda| up to 0.9999, weights
scaled up to 30x), random team sizes N in [1, 20] and random graphs (random worlds). Closed-loop
tests run the real environment with its decaying disturbance.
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
from envs.navigation import EnvParams, error_state, reset, step
from mad_gnn.lru import lru_max_modulus, nn_gain_bound
from mad_gnn.policy import PolicyConfig, magnitude_gain_report, make_policy
from tests.tiny import fresh_params

# Tests run small programs: XLA's backend optimisation level 0 halves compile time.
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
HYP = dict(max_examples=6, deadline=None, derandomize=True)  # per graph mode
ENV20 = EnvParams(max_agents=20, num_obstacles=2)  # N in [1, 20] is data: one compilation


def adversarial(params, scale, rho):
    """Scale every magnitude weight by ``scale`` (and the LRU normalisation gamma too) and put every
    LRU eigenvalue at modulus ``rho``."""

    def leaf(path, x):
        name = path[-1].key
        if name == "nu":
            return jnp.full_like(x, 1.0) * jnp.log(-jnp.log(rho))
        if name == "theta":
            return x
        if name == "gamma_log":
            return x + jnp.log(scale)
        return x * scale

    mag = jax.tree_util.tree_map_with_path(leaf, params["actor"]["magnitude"])
    return dict(params, actor=dict(params["actor"], magnitude=mag))


GRAPHS = ("scene", "ego")  # every stability property is checked in both graph modes of the direction
# The programs below take the parameters as data: a fresh policy's come from the init compiled once
# per configuration (tests/tiny.py), which would otherwise be compiled into each of them.


@pytest.fixture(scope="module", params=GRAPHS)
def mad20(request):
    return make_policy(PolicyConfig(graph=request.param), nav.spec(ENV20))


# --------------------------------------------------------------------------------------------
# exact zero-in / zero-out and geometric decay


@pytest.fixture(scope="module")
def decay_run(mad20):
    policy = mad20
    t0, horizon = 5, 40

    @fast_jit
    def program(params, k_env, k_w, n, scale, rho, zero_all):
        params = adversarial(params, scale, rho)
        obs, _ = reset(k_env, ENV20, n)
        w = jax.random.normal(k_w, (horizon, ENV20.max_agents, 4)) * obs.agent_mask[None, :, None]
        w = jnp.where((jnp.arange(horizon) <= t0)[:, None, None] & ~zero_all, w, 0.0)

        def body(carry, w_t):
            o = obs.replace(disturbance=w_t, t=jnp.ones((), jnp.int32))
            carry, rec = policy.act(params, carry, o, jax.random.PRNGKey(1))
            return carry, (rec, carry.lru)

        _, (recs, xi) = jax.lax.scan(body, policy.initial_carry(), w)
        ssm = params["actor"]["magnitude"]["ssm"]
        c = ssm["lru"]["C_re"] + 1j * ssm["lru"]["C_im"]
        readout_gain = nn_gain_bound(ssm) * jnp.linalg.norm(c, 2)  # |s| <= this * ||xi|| when z = 0
        return recs, xi, lru_max_modulus(ssm["lru"]), readout_gain, obs.agent_mask

    def run(key, n, scale, rho, zero_all):
        k_init, k_env, k_w = jax.random.split(key, 3)
        return program(fresh_params(policy.config, k_init), k_env, k_w, n, scale, rho, zero_all)

    return run, t0, horizon


@settings(**HYP)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 20),
    scale=st.sampled_from([0.3, 1.0, 5.0, 30.0]),
    rho=st.sampled_from([0.5, 0.9, 0.99, 0.9999]),
)
def test_zero_disturbance_gives_zero_magnitude_exactly(decay_run, seed, n, scale, rho):
    run, _, _ = decay_run
    recs, xi, *_ = run(jax.random.PRNGKey(seed), n, scale, rho, True)
    assert (np.asarray(xi) == 0).all()  # Phi(0) = 0 and SSM(0) = 0: the LRU never leaves 0
    assert (np.asarray(recs.magnitude) == 0).all()
    np.testing.assert_array_equal(recs.action, recs.u_base)  # u - u_base == 0 exactly


@settings(**HYP)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 20),
    scale=st.sampled_from([0.3, 1.0, 5.0, 30.0]),
    rho=st.sampled_from([0.5, 0.9, 0.99, 0.9999]),
)
def test_state_and_correction_decay_geometrically_once_w_stops(decay_run, seed, n, scale, rho):
    """For t > t0 with w_t = 0: ||xi_t|| <= max|lambda|^(t - t0) ||xi_t0|| per agent, and
    ||u_t - u_base,t|| <= sqrt(2) * gamma(NN) ||C|| ||xi_t|| -> 0."""
    run, t0, horizon = decay_run
    recs, xi, rate, readout_gain, mask = run(jax.random.PRNGKey(seed), n, scale, rho, False)
    xi, rate, readout_gain = np.asarray(xi), float(rate), float(readout_gain)
    assert rate < 1.0
    norms = np.linalg.norm(xi, axis=-1)  # (T, A)
    for k in range(1, horizon - t0):
        assert (norms[t0 + k] <= rate**k * norms[t0] * (1 + 1e-4) + 1e-30).all()
    # u - u_base = M * D (formed from the record: subtracting u_base in float32 would add rounding noise)
    corr = np.asarray(recs.magnitude, np.float64) * np.linalg.norm(np.asarray(recs.direction, np.float64), axis=-1)
    assert (corr[t0 + 1 :] <= math.sqrt(2) * readout_gain * norms[t0 + 1 :] * (1 + 1e-4) + 1e-30).all()
    envelope = math.sqrt(2) * readout_gain * rate ** (horizon - 1 - t0) * norms[t0]
    assert (corr[-1] <= envelope * (1 + 1e-4) + 1e-30).all()


def test_correction_vanishes_numerically(decay_run):
    """With |lambda| = 0.5 and unscaled weights, u - u_base is below 1e-6 within 35 steps after w stops."""
    run, t0, horizon = decay_run
    recs, *_ = run(jax.random.PRNGKey(3), 7, 1.0, 0.5, False)
    corr = np.asarray(recs.magnitude) * np.linalg.norm(np.asarray(recs.direction), axis=-1)
    assert corr[: t0 + 1].max() > 1e-3 and corr[-1].max() < 1e-6


# --------------------------------------------------------------------------------------------
# empirical gain of the magnitude vs the analytic bound


@pytest.fixture(scope="module")
def gain_run(mad20):
    policy = mad20

    @fast_jit
    def program(params, k_env, k_est, n, scale, rho):
        params = adversarial(params, scale, rho)
        obs, _ = reset(k_env, ENV20, n)
        return magnitude_gain_report(policy, params, obs, k_est, horizon=6, steps=40, lr=0.1, restarts=2)

    def run(key, n, scale, rho):
        k_init, k_env, k_est = jax.random.split(key, 3)
        return program(fresh_params(policy.config, k_init), k_env, k_est, n, scale, rho)

    return run


@settings(max_examples=4, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 20),
    scale=st.sampled_from([0.5, 1.0, 5.0]),
    rho=st.sampled_from([0.5, 0.9, 0.999]),
)
def test_empirical_gain_never_exceeds_the_bound(gain_run, seed, n, scale, rho):
    report = gain_run(jax.random.PRNGKey(seed), n, scale, rho)
    est, bound = float(report["estimate"]), float(report["bound"])
    print(f"N={n} scale={scale} rho={rho}: empirical gain {est:.4g} <= analytic bound {bound:.4g}")
    assert np.isfinite(bound) and 0 < est <= bound * (1 + 1e-5)


# --------------------------------------------------------------------------------------------
# closed loop in the environment


def closed_loop(policy, env, horizon):
    """Roll out untrained policies (no episode resets) from random inits, one per run.

    Returns ``f(keys (R,), n (R,), disturbance_scale, adversarial) -> (||e_t||, ||w_t||)`` per run
    (one compiled program for all runs, the initialisations beside it), e = [p - g, v] stacked over
    agents, w_0 = e_0 (paper: w_0 = x_0). ``adversarial`` replaces the direction by |D| = 1 pointing
    away from the goal."""

    def run(params, k_env, key, n, scale, adversarial):
        obs, state = reset(k_env, env, n)

        def body(c, k):
            state, obs, carry = c
            k_act, k_w = jax.random.split(k)
            carry, rec = policy.act(params, carry, obs, k_act)
            gp = obs.agent_obs[:, 4:6]
            away = -gp / jnp.maximum(jnp.linalg.norm(gp, axis=-1, keepdims=True), 1e-12)
            u_adv = (rec.u_base + rec.magnitude[:, None] * away) * obs.agent_mask[:, None]
            u = jnp.where(adversarial, u_adv, rec.action)
            w = (
                scale
                * env.disturbance_std
                * jnp.exp(-env.disturbance_decay * (state.t + 1.0))
                * jax.random.normal(k_w, (env.max_agents, 4))
            )
            obs, state, *_ = step(k_w, state, u, env, disturbance=w)
            return (state, obs, carry), (error_state(state), obs.disturbance)

        e0 = error_state(state)
        _, (e, w) = jax.lax.scan(body, (state, obs, policy.initial_carry()), jax.random.split(key, horizon))
        e = jnp.concatenate([e0[None], e])
        w = jnp.concatenate([e0[None], w])
        flat = lambda x: jnp.linalg.norm(x.reshape(x.shape[0], -1), axis=-1)
        return flat(e), flat(w)

    program = fast_jit(jax.vmap(run, in_axes=(0, 0, 0, 0, None, None)))

    def runs(keys, n, scale, adversarial):
        k_init, k_env, k_run = np.moveaxis(np.stack([np.asarray(jax.random.split(k, 3)) for k in keys]), 1, 0)
        inits = [jax.device_get(fresh_params(policy.config, k)) for k in k_init]
        return program(jax.tree.map(lambda *x: np.stack(x), *inits), k_env, k_run, n, scale, adversarial)

    return runs


RUNS = 12
HORIZON = 120
FREE = EnvParams(max_agents=8, num_obstacles=0)
OBSTACLES = EnvParams(max_agents=8, num_obstacles=3)


def _inits(seed):
    rng = np.random.default_rng(seed)
    return jax.random.split(jax.random.PRNGKey(seed), RUNS), jnp.asarray(rng.integers(1, 9, RUNS))


def _summary(e, w):
    e, w = np.asarray(e), np.asarray(w)
    l2_ratio = np.sqrt((e**2).sum(1)) / np.sqrt((w**2).sum(1))
    return e[:, 0], e[:, -1], l2_ratio


@pytest.fixture(scope="module", params=GRAPHS)
def free_mad(request):
    """MAD-GNN in obstacle-free worlds (shared by the convergence and contrast tests)."""
    return closed_loop(make_policy(PolicyConfig(graph=request.param), nav.spec(FREE)), FREE, HORIZON)(
        *_inits(0), 1.0, False
    )


@pytest.fixture(scope="module", params=GRAPHS)
def obstacle_loop(request):
    return closed_loop(make_policy(PolicyConfig(graph=request.param), nav.spec(OBSTACLES)), OBSTACLES, HORIZON)


def test_closed_loop_converges_without_obstacles(free_mad):
    e0, e_end, ratio = _summary(*free_mad)
    print(
        f"MAD-GNN, no obstacles: ||e_0|| {e0.min():.2f}..{e0.max():.2f} -> ||e_T|| max {e_end.max():.2e}; "
        f"||e||_2/||w||_2 max {ratio.max():.2f}"
    )
    assert (e_end < 1e-3 * e0).all()


def test_closed_loop_l2_gain_bounded_with_obstacles(obstacle_loop):
    """||e||_2 / ||w||_2 stays bounded, and does not grow when the disturbance is 4x larger."""
    ratios = {}
    for scale in (1.0, 4.0):
        e0, e_end, ratio = _summary(*obstacle_loop(*_inits(1), scale, False))
        ratios[scale] = ratio
        print(
            f"MAD-GNN, obstacles, w x{scale}: ||e||_2/||w||_2 in [{ratio.min():.2f}, {ratio.max():.2f}], "
            f"||e_T|| max {e_end.max():.2e}"
        )
        assert np.isfinite(ratio).all() and ratio.max() < 20.0
    assert ratios[4.0].max() < 2 * ratios[1.0].max()


def test_adversarial_direction_stays_bounded_and_converges(obstacle_loop):
    e, w = obstacle_loop(*_inits(2), 1.0, True)
    e0, e_end, ratio = _summary(e, w)
    print(
        f"adversarial direction: max_t ||e_t|| / ||e_0|| = {(np.asarray(e).max(1) / e0).max():.2f}, "
        f"||e_T|| max {e_end.max():.2e}, ||e||_2/||w||_2 max {ratio.max():.2f}"
    )
    assert ratio.max() < 20.0
    assert (e_end < 1e-2 * e0).all()


@pytest.fixture(scope="module")
def free_no_stability():
    return closed_loop(make_policy(PolicyConfig(variant="no_stability"), nav.spec(FREE)), FREE, HORIZON)(
        *_inits(0), 1.0, False
    )


def test_contrast_untrained_no_stability_does_not_converge(free_mad, free_no_stability):
    """Reported, not a guarantee: the untrained InforMARL-style policy (ablation 1) wanders off,
    while MAD-GNN from the same inits and worlds converges."""
    e_ns, w_ns = free_no_stability
    e0, end_ns, ratio_ns = _summary(e_ns, w_ns)
    _, end_mad, ratio_mad = _summary(*free_mad)
    print(
        f"no_stability: ||e_T|| median {np.median(end_ns):.2f} (||e_0|| median {np.median(e0):.2f}), "
        f"||e||_2/||w||_2 median {np.median(ratio_ns):.1f}; MAD-GNN ||e_T|| max {end_mad.max():.1e}, "
        f"ratio median {np.median(ratio_mad):.1f}"
    )
    assert np.median(end_ns) > 0.1  # what we observe: no convergence
    assert np.median(end_ns) > 1e3 * end_mad.max()
