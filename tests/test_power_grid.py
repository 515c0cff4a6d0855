"""The power-grid system: physics against a fine ODE solution, the LQR against SciPy, equilibrium
and convergence, padding, the disturbance observer, faults, the boundary checks, the ieee39 data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_discrete_are

from envs import ieee39, registry
from envs import power_grid as pg
from envs.power_grid import PowerGrid, PowerGridParams
from envs.system import check_system

SYSTEM = PowerGrid()
T = 50
IEEE = PowerGridParams(instance="ieee39")
SYN8 = PowerGridParams(instance="synthetic", max_agents=8)
TRIP10 = PowerGridParams(instance="synthetic", max_agents=10, num_line_trips=2)


# Every call goes through a compiled program, with the parameters as a traced argument: one
# program per set of static fields (instance, sizes, trips), whatever the physical constants. (Op
# by op dispatch would compile each primitive of the loops on its own, which costs more.)
reset_fn = jax.jit(lambda key, params, n: pg.reset(key, params, n))
step_fn = jax.jit(lambda key, s, u, params: pg.step(key, s, u, params))  # the disturbance sampled
step_w_fn = jax.jit(lambda key, s, u, params, w: pg.step(key, s, u, params, disturbance=w))
lqr_fn = jax.jit(lambda s, params, discount: (pg.lqr_problem(s, params, discount), pg.lqr_gain(s, params, discount)))
nominal_fn = jax.jit(SYSTEM.nominal_model)
observe_fn = jax.jit(pg.observe)


@jax.jit
def rollout_fn(key, params, n, use_lqr, gain, noise):
    """One episode: ``u = u_base`` (droop) or, with ``use_lqr``, ``-K e``; the disturbance is
    sampled (``noise``) or zero."""
    obs0, s0 = pg.reset(key, params, n)

    def body(s, k):
        u = jnp.where(use_lqr, pg.lqr_action(s, params, gain), pg.base_controller(s, params))
        w = jnp.where(noise, 1.0, 0.0) * jnp.stack(
            [jnp.zeros(params.max_agents), pg.sample_disturbance(k, params, s.t + 1, s.grid.inertia)], -1
        )
        obs, s1, r, done, info = pg.step(k, s, u, params, disturbance=w)
        return s1, (s1, obs, r, info)

    _, (states, obss, rs, infos) = jax.lax.scan(body, s0, jax.random.split(jax.random.fold_in(key, 1), T))
    return obs0, s0, states, obss, rs, infos


def droop_episode(params, key, n, noise=True):
    gain = jnp.zeros((params.max_agents, params.max_agents, 2))
    return rollout_fn(key, params, n, False, gain, noise)


def _connected(adj):
    adj = np.asarray(adj, bool)
    seen = np.zeros(len(adj), bool)
    seen[0] = True
    for _ in range(len(adj)):
        seen |= adj[seen].any(axis=0)
    return seen.all()


# --------------------------------------------------------------------------------------------
# 1. physics


@pytest.mark.parametrize("instance,n,slots,trips", [("ieee39", 10, 10, 0), ("synthetic", 6, 8, 1)])
def test_physics_matches_a_fine_ode_solution(instance, n, slots, trips):
    """Five control intervals with random u and w (held per interval) against SciPy's DOP853 at
    rtol 1e-12 of the same continuous model: within 1e-6 (x64, the default 20 RK4 substeps)."""
    with jax.enable_x64(True):
        params = PowerGridParams(instance=instance, max_agents=slots, num_line_trips=trips)
        _, s = reset_fn(jax.random.PRNGKey(3), params, n)
        g = jax.device_get(s.grid)
        b, m, d, p = g.b[:n, :n], g.inertia[:n], g.damping[:n], g.power[:n]
        rng = np.random.default_rng(0)
        us, ws = np.zeros((5, slots, 1)), np.zeros((5, slots, 2))
        us[:, :n, 0] = rng.normal(0, 0.5, (5, n))
        ws[:, :n] = rng.normal(0, 0.02, (5, n, 2))

        def scan(s, uw):
            _, s1, _, _, _ = pg.step(jax.random.PRNGKey(0), s, uw[0], params, disturbance=uw[1])
            return s1, (s1.delta, s1.omega)

        deltas, omegas = jax.device_get(jax.jit(lambda s: jax.lax.scan(scan, s, (us, ws))[1])(s))

    def rhs(_, x, u):
        dl, om = x[:n], x[n:]
        flows = (b * np.sin(dl[:, None] - dl[None, :])).sum(axis=1)
        return np.concatenate([om, (p - d * om - flows + u) / m])

    x = np.concatenate([np.asarray(s.delta)[:n], np.asarray(s.omega)[:n]])
    for k in range(5):
        x = solve_ivp(rhs, (0.0, params.dt), x, args=(us[k, :n, 0],), method="DOP853", rtol=1e-12, atol=1e-12).y[:, -1]
        x = x + np.concatenate([ws[k, :n, 0], ws[k, :n, 1]])
        np.testing.assert_allclose(deltas[k, :n], x[:n], atol=1e-6, rtol=0)
        np.testing.assert_allclose(omegas[k, :n], x[n:], atol=1e-6, rtol=0)
        assert not deltas[k, n:].any() and not omegas[k, n:].any()


# --------------------------------------------------------------------------------------------
# 2. the LQR


def test_lqr_matches_scipy():
    """The doubling algorithm's gain equals SciPy's DARE solution on the same linearisation (x64, a
    padded synthetic grid); the closed loop is stable; padded slots get no gain."""
    n, slots = 6, 8
    with jax.enable_x64(True):
        params = PowerGridParams(instance="synthetic", max_agents=slots, num_line_trips=1, q_angle=0.5)
        _, s = reset_fn(jax.random.PRNGKey(1), params, n)
        problem, gain = lqr_fn(s, params, 0.99)
        a, b, q, r = (np.asarray(x) for x in problem)
        gain = np.asarray(gain)
    x = solve_discrete_are(a, b, q, r)
    want = np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)
    got = gain.reshape(slots, 2 * slots)
    np.testing.assert_allclose(got, want, atol=1e-9 * np.abs(want).max(), rtol=0)
    assert np.abs(np.linalg.eigvals(a - b @ got)).max() < 0.99  # sqrt(0.99)-scaled closed loop
    assert not gain[n:].any() and not gain[:, n:].any()
    # the common angle mode is an eigenvalue 0 of the error coordinates' map, not 1
    common = np.zeros((slots, 2))
    common[:n, 0] = 1.0
    np.testing.assert_allclose(a @ common.reshape(-1), 0.0, atol=1e-9)


def test_lqr_ieee39_float32_and_as_a_baseline():
    """On ieee39, in float32, the gain is SciPy's (on the same linearisation) to 1e-4 relative, and
    acting with it costs less than droop alone over an episode (same grid, same noise)."""
    params = IEEE
    _, s = reset_fn(jax.random.PRNGKey(0), params, 10)
    (a, b, q, r), gain = lqr_fn(s, params, 1.0)
    a, b, q, r = (np.asarray(x, np.float64) for x in (a, b, q, r))
    x = solve_discrete_are(a, b, q, r)
    want = np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)
    np.testing.assert_allclose(np.asarray(gain).reshape(10, 20), want, atol=1e-4 * np.abs(want).max(), rtol=0)
    droop = rollout_fn(jax.random.PRNGKey(0), params, 10, False, gain, True)[4].sum()
    lqr = rollout_fn(jax.random.PRNGKey(0), params, 10, True, gain, True)[4].sum()
    assert lqr > 1.3 * droop  # rewards are negative: at least 30% less cost


# --------------------------------------------------------------------------------------------
# 3. equilibrium and convergence


def test_equilibrium_is_kept_and_droop_converges():
    params = SYN8
    still = PowerGridParams(instance="synthetic", max_agents=8, init_angle_std=0.0, init_impulse_std=0.0)
    _, s0, states, _, rs, _ = droop_episode(still, jax.random.PRNGKey(5), 7, noise=False)
    np.testing.assert_allclose(
        np.asarray(states.delta), np.broadcast_to(np.asarray(s0.grid.delta_star), (T, 8)), atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(states.omega), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(rs), 0.0, atol=1e-10)
    # from the initial deviation, with decaying noise and droop only, the error state converges
    obs0, s0, states, _, rs, infos = droop_episode(params, jax.random.PRNGKey(5), 7)
    e0 = float(jnp.linalg.norm(pg.error_state(s0)))
    assert e0 > 0.3 and float(infos.error_norm[-1]) < 0.03 * e0
    np.testing.assert_allclose(np.asarray(obs0.disturbance), np.asarray(pg.error_state(s0)), atol=1e-6)  # w_0 = e_0
    first = -float(rs[0].sum()) / 7
    assert 0.05 < first < 2.0 and -float(rs[-1].sum()) / 7 < 1e-3  # O(0.1-1) per agent at first, ~0 at the end
    # absolute angles may drift by a common constant; their differences settle at the equilibrium's
    drift = np.asarray(states.delta[-1, :7] - s0.grid.delta_star[:7])
    np.testing.assert_allclose(drift - drift.mean(), 0.0, atol=0.02)


# --------------------------------------------------------------------------------------------
# 4. padding, jit and vmap


def test_padding_invariance():
    """A 5-bus synthetic grid in 5 slots and in 8: the same grid, episode, rewards, observations."""
    key = jax.random.PRNGKey(11)
    small, big = PowerGridParams(instance="synthetic", max_agents=5), SYN8
    out5, out8 = droop_episode(small, key, 5), droop_episode(big, key, 5)
    for name in ("b", "inertia", "damping", "power", "delta_star", "positions"):
        x5, x8 = np.asarray(getattr(out5[1].grid, name)), np.asarray(getattr(out8[1].grid, name))
        np.testing.assert_allclose(x8[tuple(slice(0, 5) for _ in x5.shape)], x5, atol=1e-6, err_msg=name)
    _, _, st5, ob5, r5, _ = out5
    _, _, st8, ob8, r8, _ = out8
    np.testing.assert_allclose(np.asarray(st8.delta[:, :5]), np.asarray(st5.delta), atol=1e-5)
    np.testing.assert_allclose(np.asarray(st8.omega[:, :5]), np.asarray(st5.omega), atol=1e-5)
    np.testing.assert_allclose(np.asarray(r8[:, :5]), np.asarray(r5), atol=1e-5)
    np.testing.assert_allclose(np.asarray(ob8.nodes[:, :5]), np.asarray(ob5.nodes), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(ob8.adj[:, :5, :5]), np.asarray(ob5.adj))
    np.testing.assert_allclose(np.asarray(ob8.disturbance[:, :5]), np.asarray(ob5.disturbance), atol=1e-5)
    for x in (st8.delta, st8.omega, r8, ob8.nodes, ob8.disturbance, ob8.u_base, ob8.agent_obs):
        assert not np.asarray(x)[:, 5:].any()
    assert not np.asarray(ob8.adj)[:, 5:].any() and not np.asarray(ob8.adj)[:, :, 5:].any()


def test_vmap_over_keys_and_team_sizes():
    """One program serves every team size: vmapped over keys and over num_agents as data; every
    sampled grid is connected and power-balanced, padded slots are inert."""
    params = SYN8
    keys = jax.random.split(jax.random.PRNGKey(2), 6)
    ns = jnp.array([1, 2, 3, 5, 8, 8])

    def episode(k, n):
        obs, s = pg.reset(k, params, n)
        obs, s, r, done, info = pg.step(k, s, pg.base_controller(s, params), params)
        return obs, s, r

    obs, s, r = jax.jit(jax.vmap(episode))(keys, ns)
    assert obs.nodes.shape == (6, 8, pg.NODE_DIM) and r.shape == (6, 8)
    for i, n in enumerate(np.asarray(ns)):
        b = np.asarray(s.grid.b[i])
        assert _connected(b[:n, :n] > 0) and not b[n:].any() and not b[:, n:].any()
        assert abs(float(s.grid.power[i].sum())) < 1e-5
        assert np.asarray(obs.agent_mask[i]).sum() == n and not np.asarray(r[i, n:]).any()
        np.testing.assert_array_equal(np.asarray(obs.adj[i]), (b > 0))  # G_c = the lines by default
    assert np.asarray(s.grid.b[4] != s.grid.b[5]).any()  # different keys, different grids


# --------------------------------------------------------------------------------------------
# 5. the disturbance observer and faults


def test_disturbance_reconstruction():
    key, k = jax.random.PRNGKey(5), jax.random.PRNGKey(9)
    obs, s = reset_fn(key, IEEE, 10)
    u = pg.base_controller(s, IEEE) + 0.1
    obs1, s1, *_ = step_fn(k, s, u, IEEE)
    injected = np.stack([np.zeros(10), np.asarray(pg.sample_disturbance(k, IEEE, 1, s.grid.inertia))], -1)
    np.testing.assert_allclose(np.asarray(obs1.disturbance), injected, atol=1e-6)  # no mismatch: w is the noise
    nominal = nominal_fn(s, u, IEEE)
    np.testing.assert_allclose(np.asarray(obs1.disturbance[:, 1]), np.asarray(s1.omega - nominal.omega), atol=1e-6)

    for mismatched, n in ((IEEE.replace(nominal_inertia_scale=1.3, nominal_damping_scale=0.5), 10), (TRIP10, 10)):
        obs, s = reset_fn(key, mismatched, n)
        assert mismatched is not TRIP10 or np.asarray(s.grid.tripped).any()
        obs1, s1, *_ = step_fn(k, s, u, mismatched)
        nominal = nominal_fn(s, u, mismatched)
        w = np.stack([np.asarray(s1.delta - nominal.delta), np.asarray(s1.omega - nominal.omega)], -1)
        np.testing.assert_allclose(np.asarray(obs1.disturbance), w, atol=1e-6)  # x_t - f_nom(x_{t-1}, u_{t-1})
        noise = np.asarray(pg.sample_disturbance(k, mismatched, 1, s.grid.inertia))
        assert np.abs(np.asarray(obs1.disturbance[:, 1]) - noise).max() > 1e-3  # ... which is not the noise


def test_line_trips_are_a_plant_fault():
    """Tripped lines keep the grid connected, leave the model's lines and G_c alone, and move the
    plant's equilibrium: the plant rests there, and the error state is measured about it."""
    quiet = TRIP10.replace(init_angle_std=0.0, init_impulse_std=0.0, disturbance_std=0.0)
    episodes = [reset_fn(k, quiet, 10) for k in jax.random.split(jax.random.PRNGKey(6), 6)]
    for obs, s in episodes:
        tripped = np.asarray(s.grid.tripped)
        assert np.triu(tripped, 1).sum() <= 2 and (tripped == tripped.T).all()
        assert _connected(np.asarray(s.grid.b) > 0) and float(s.grid.eq_residual) < 1e-5
        np.testing.assert_array_equal(np.asarray(obs.adj), np.asarray(s.grid.b_nom) > 0)
        np.testing.assert_array_equal(np.asarray(s.grid.b)[~tripped], np.asarray(s.grid.b_nom)[~tripped])
    obs, s = next(e for e in episodes if np.asarray(e[1].grid.tripped).any())
    assert np.abs(np.asarray(s.grid.delta_eq - s.grid.delta_star)).max() > 1e-3  # the trips moved it
    # the plant at its own equilibrium stays there (droop, no noise), where the model would move
    at_eq = s.replace(delta=s.grid.delta_eq)
    _, s1, r, _, info = step_fn(jax.random.PRNGKey(0), at_eq, pg.base_controller(at_eq, quiet), quiet)
    np.testing.assert_allclose(np.asarray(pg.error_state(s1)), 0.0, atol=1e-5)
    assert float(jnp.abs(s1.disturbance).max()) > 1e-4


def test_communication_faults_act_on_the_graph_only():
    key = jax.random.PRNGKey(8)
    faulty = IEEE.replace(link_drop_prob=0.5)
    out = {}
    for name, p in (("base", IEEE), ("faulty", faulty)):
        obs, s = reset_fn(key, p, 10)
        obs1, s1, r, _, _ = step_fn(jax.random.PRNGKey(1), s, pg.base_controller(s, p), p)
        out[name] = (obs, obs1, s1, r)
    # the same physics and rewards
    np.testing.assert_array_equal(np.asarray(out["faulty"][2].omega), np.asarray(out["base"][2].omega))
    np.testing.assert_array_equal(np.asarray(out["faulty"][3]), np.asarray(out["base"][3]))
    full = np.asarray(out["base"][0].adj)
    assert full.sum() == 90  # the Kron-reduced network couples every pair
    for obs in out["faulty"][:2]:
        adj = np.asarray(obs.adj)
        assert (adj <= full).all() and 20 < adj.sum() < 70 and (adj == adj.T).all()
        assert not np.asarray(obs.edges)[~adj].any()
    assert (np.asarray(out["faulty"][0].adj) != np.asarray(out["faulty"][1].adj)).any()  # redrawn each step
    # G_c by a communication radius on the bus positions
    s = out["base"][2]
    radius = PowerGridParams(instance="ieee39", comm_graph="radius", comm_radius=1.0)
    pos = np.asarray(ieee39.POSITIONS)
    near = (np.linalg.norm(pos[:, None] - pos[None], axis=-1) < 1.0) & ~np.eye(10, dtype=bool)
    np.testing.assert_array_equal(np.asarray(pg.communication_graph(s.grid, radius, s.agent_mask)), near)
    assert 0 < near.sum() < 90


# --------------------------------------------------------------------------------------------
# 6. the boundary and the data


@pytest.mark.parametrize(
    "kwargs,field",
    [
        ({"inertia_range": (0.0, 0.3)}, "inertia_range"),
        ({"inertia_range": (-0.1, 0.3)}, "inertia_range"),
        ({"damping_range": (0.0, 0.01)}, "damping_range"),
        ({"damping_range": (0.02, 0.01)}, "damping_range"),
        ({"susceptance_range": (0.0, 1.0)}, "susceptance_range"),
        ({"instance": "ieee39", "max_agents": 8}, "max_agents"),
        ({"link_drop_prob": 1.5}, "link_drop_prob"),
        ({"extra_line_prob": -0.1}, "extra_line_prob"),
        ({"dt": 0.0}, "dt"),
        ({"instance": "ieee118"}, "instance"),
        ({"comm_graph": "wifi"}, "comm_graph"),
        ({"substeps": 0}, "substeps"),
        ({"link_drop_symmetric": 1}, "link_drop_symmetric"),
        ({"droop": -1.0}, "droop"),
        ({"nominal_inertia_scale": 0.0}, "nominal_inertia_scale"),
        (
            {
                "instance": "explicit",
                "max_agents": 4,
                "grid_b": ((0, 1, 0, 0), (1, 0, 0, 0), (0, 0, 0, 1), (0, 0, 1, 0)),
                "grid_inertia": (0.2,) * 4,
                "grid_damping": (0.01,) * 4,
                "grid_delta": (0.0,) * 4,
            },
            "grid_b",
        ),
        (
            {
                "instance": "explicit",
                "max_agents": 3,
                "grid_b": ((0, 1, 1), (1, 0, 1), (1, 1, 0)),
                "grid_inertia": (0.2, 0.0, 0.2),
                "grid_damping": (0.01,) * 3,
                "grid_delta": (0.0,) * 3,
            },
            "grid_inertia",
        ),
        (
            {
                "instance": "explicit",
                "max_agents": 3,
                "grid_b": ((0, 1, 1), (1, 0, 1), (1, 1, 0)),
                "grid_inertia": (0.2,) * 3,
                "grid_damping": (0.01,) * 3,
                "grid_delta": (0.0,) * 3,
                "num_line_trips": 2,
            },
            "num_line_trips",
        ),
        (
            {
                "instance": "explicit",
                "max_agents": 3,
                "grid_b": ((0, 1, 1), (1, 0, 1), (1, 1, 0)),
                "comm_graph": "radius",
                "grid_inertia": (0.2,) * 3,
                "grid_damping": (0.01,) * 3,
                "grid_delta": (0.0,) * 3,
            },
            "grid_positions",
        ),
        ({"grid_b": ((0, 1), (1, 0))}, "grid_b"),
    ],
)
def test_bad_parameters_are_refused_by_name(kwargs, field):
    with pytest.raises(ValueError, match=rf"PowerGridParams\.{field}\b"):
        PowerGridParams(**kwargs)


def test_team_size_is_checked():
    with pytest.raises(ValueError, match="num_agents"):
        pg.reset(jax.random.PRNGKey(0), PowerGridParams(max_agents=5), 6)
    with pytest.raises(ValueError, match="num_agents must be 10"):
        pg.reset(jax.random.PRNGKey(0), PowerGridParams(instance="ieee39", max_agents=12), 9)
    with pytest.raises(ValueError, match="q_control"):
        pg.lqr_gain(reset_fn(jax.random.PRNGKey(0), IEEE, 10)[1], IEEE.replace(q_control=0.0))


def test_params_are_static_hashable_and_sweepable():
    p = SYSTEM.params_from_dict({"instance": "synthetic", "max_agents": 6, "inertia_range": [0.1, 0.2]})
    assert p.inertia_range == (0.1, 0.2) and hash(p) == hash(PowerGridParams(max_agents=6, inertia_range=(0.1, 0.2)))
    with pytest.raises(ValueError, match="unknown"):
        SYSTEM.params_from_dict({"mass": 1.0})
    line = np.array([[0, 2.0, 0], [2.0, 0, 1.0], [0, 1.0, 0]])  # numpy and lists become tuples
    explicit = PowerGridParams(
        instance="explicit",
        max_agents=4,
        grid_b=line,
        grid_inertia=[0.2, 0.3, 0.2],
        grid_damping=[0.01] * 3,
        grid_delta=[0.1, 0.0, -0.1],
    )
    hash(explicit)
    obs, s = reset_fn(jax.random.PRNGKey(0), explicit, 3)
    np.testing.assert_allclose(
        np.asarray(s.grid.power[:3]), [2 * np.sin(0.1), -2 * np.sin(0.1) + np.sin(0.1), -np.sin(0.1)], atol=1e-6
    )

    # a sweep over model mismatch is a vmap over a leaf (one program)
    def residual(scale):
        return pg.step(jax.random.PRNGKey(1), s, jnp.zeros((4, 1)), explicit.replace(nominal_inertia_scale=scale))[0]

    w = np.asarray(jax.jit(jax.vmap(residual))(jnp.array([0.8, 1.0, 1.25])).disturbance)
    noise = np.asarray(pg.sample_disturbance(jax.random.PRNGKey(1), explicit, 1, s.grid.inertia))
    np.testing.assert_allclose(w[1, :3, 1], noise[:3], atol=1e-6)  # no mismatch at scale 1
    assert np.abs(w[0] - w[1]).max() > 1e-4 and np.abs(w[2] - w[1]).max() > 1e-4
    assert jax.tree.map(lambda _: None, explicit).dt is None  # a tree of None (as JAX builds) is no error


def test_ieee39_data():
    """The shipped reduced network: symmetric, positive couplings with a zero diagonal; the power
    balances at the equilibrium; the linearised modes are the 0.5-2 Hz electromechanical ones."""
    b = np.asarray(ieee39.B_RED)
    d = np.asarray(ieee39.DELTA_STAR)
    assert b.shape == (10, 10) and (b == b.T).all() and not np.diag(b).any() and (b[~np.eye(10, dtype=bool)] > 0).all()
    p = (b * np.sin(d[:, None] - d[None, :])).sum(axis=1)
    np.testing.assert_allclose(p, ieee39.P_EFF, atol=1e-10)
    assert abs(p.sum()) < 1e-10
    m = ieee39.inertia()
    np.testing.assert_allclose(m, 2 * np.asarray(ieee39.H) / (120 * np.pi))
    lap = b * np.cos(d[:, None] - d[None, :])
    lap = np.diag(lap.sum(axis=1)) - lap
    hz = np.sqrt(np.sort(np.linalg.eigvals(lap / m[:, None]).real)[1:]) / (2 * np.pi)
    assert 0.5 < hz.min() and hz.max() < 2.0


def test_ieee39_data_against_its_source():
    """Re-derived from PYPOWER's case39 (the test extras install it): the same numbers."""
    pytest.importorskip("pypower")
    d = ieee39.derive()
    np.testing.assert_allclose(d["P_ELEC"], d["P_GEN"], atol=1e-9)  # the reduction reproduces the power flow
    for name in ("B_RED", "DELTA_STAR", "E_MAG", "P_EFF"):
        np.testing.assert_allclose(np.asarray(getattr(ieee39, name)), d[name], rtol=1e-10, atol=1e-11, err_msg=name)


# --------------------------------------------------------------------------------------------
# the protocol


def test_protocol_spec_metrics_and_plot(tmp_path):
    system = registry.get("power_grid")
    check_system(system)
    params = SYN8
    spec = system.spec(params)
    assert (spec.action_dim, spec.disturbance_dim, spec.obs_dim, spec.node_dim, spec.edge_dim) == (1, 2, 6, 7, 2)
    assert spec.max_agents == spec.num_nodes == 8 and spec.episode_length == T
    obs0, s0, states, obss, rs, infos = droop_episode(params, jax.random.PRNGKey(5), 7)
    assert bool(obss.t[-1] == T)
    metrics = system.episode_metrics(infos, 7)
    assert 0 < float(metrics["max_freq_dev_hz"]) < 1 and float(metrics["final_error_norm"]) < 0.05
    assert float(metrics["mean_abs_control"]) > 0
    # frame-relative messages: a common shift of every angle changes no message
    key = jax.random.PRNGKey(0)
    obs, shifted = (observe_fn(s, params, key) for s in (s0, s0.replace(delta=s0.delta + 0.3 * s0.agent_mask)))
    np.testing.assert_allclose(np.asarray(shifted.ego_nodes), np.asarray(obs.ego_nodes), atol=1e-5)
    assert np.abs(np.asarray(obs.ego_nodes)[:, :, 0]).max() > 0.01  # the relative angles are there
    traj = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), s0, states)
    assert pg.plot_episode(traj, params, str(tmp_path / "f.png")).endswith(".png")
    short = jax.tree.map(lambda x: x[:3], traj)
    gif = pg.save_gif(short, params, str(tmp_path / "f.gif"))
    assert (tmp_path / "f.gif").stat().st_size > 0 and gif.endswith(".gif")
