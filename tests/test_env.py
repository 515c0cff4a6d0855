"""Properties of the padded navigation environment beyond the recorded episodes."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import jraph
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs import navigation as nav
from envs.navigation import EnvParams, reset, reset_to, step
from tests.helpers_reference import to_graphs_tuple


def min_clearance(pos, radius, others=None, other_radius=0.0):
    """Smallest gap between disks (negative means overlap)."""
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 1e9
    gap = d.min() - 2 * radius if len(pos) > 1 else np.inf
    if others is not None and len(others):
        gap = min(gap, (np.linalg.norm(pos[:, None] - others[None], axis=-1) - radius - other_radius).min())
    return gap


@pytest.mark.parametrize("n", [1, 5, 20, 50])
def test_reset_placements_are_valid(n):
    params = EnvParams(max_agents=50, num_obstacles=3)
    _, states = jax.jit(jax.vmap(lambda k: reset(k, params, n)))(jax.random.split(jax.random.PRNGKey(n), 64))
    inner = params.world_size * params.spawn_fraction
    for b in range(64):
        a, g, o = (np.asarray(x[b]) for x in (states.agent_pos, states.goal_pos, states.obstacle_pos))
        a, g = a[:n], g[:n]
        assert np.all(np.abs(a) <= params.world_size) and np.all(np.abs(g) <= inner) and np.all(np.abs(o) <= inner)
        assert min_clearance(a, params.agent_radius, o, params.obstacle_radius) >= 0
        assert min_clearance(g, params.goal_radius, o, params.obstacle_radius) >= 0
    np.testing.assert_array_equal(np.asarray(states.agent_pos[:, n:]), 0.0)
    assert np.all(np.asarray(states.agent_vel) == 0)


def test_reset_is_deterministic_and_key_dependent():
    params = EnvParams()
    _, s1 = reset(jax.random.PRNGKey(3), params, 5)
    _, s2 = reset(jax.random.PRNGKey(3), params, 5)
    _, s3 = reset(jax.random.PRNGKey(4), params, 5)
    np.testing.assert_array_equal(s1.agent_pos, s2.agent_pos)
    assert not np.allclose(s1.agent_pos, s3.agent_pos)


def test_one_program_serves_every_team_size():
    """num_agents is data: a vmap over team sizes compiles once and masks correctly."""
    params = EnvParams(max_agents=8, num_obstacles=2)
    sizes = jnp.array([1, 3, 5, 8])

    @jax.jit
    def run(keys, sizes):
        def one(key, n):
            k0, k1 = jax.random.split(key)
            obs, state = reset(k0, params, n)

            def body(carry, k):
                s, _ = carry
                a = jax.random.uniform(k, (params.max_agents, 2), minval=-1, maxval=1)
                o, s, r, done, info = step(k, s, a, params)
                return (s, o), (r, o.adj, info.agent_collisions)

            return jax.lax.scan(body, (state, obs), jax.random.split(k1, params.episode_length))

        return jax.vmap(one)(keys, sizes)

    (final, obs), (r, adj, coll) = run(jax.random.split(jax.random.PRNGKey(0), 4), sizes)
    assert run._cache_size() == 1
    for b, n in enumerate(np.asarray(sizes)):
        A = params.max_agents
        assert np.all(np.asarray(r[b, :, n:]) == 0)
        inactive = np.r_[n:A, A + n : 2 * A]
        assert not np.asarray(adj[b][:, inactive]).any() and not np.asarray(adj[b][:, :, inactive]).any()
        assert np.all(np.asarray(final.agent_pos[b, n:]) == 0) and np.all(np.asarray(final.agent_vel[b, n:]) == 0)
        assert np.all(np.asarray(coll[b, :, n:]) == 0)
        assert np.all(np.asarray(obs.ego_nodes[b, n:]) == 0)


def test_padded_slots_do_not_change_active_agents():
    """The same episode, padded or not, gives the same trajectories and rewards."""
    key = jax.random.PRNGKey(7)
    small, big = EnvParams(max_agents=3), EnvParams(max_agents=7)
    _, s_small = reset(key, small, 3)
    _, s_big = reset_to(big, s_small.agent_pos, s_small.goal_pos, s_small.obstacle_pos)

    @jax.jit  # one program per step of both; op by op is slower
    def both(k, t, s_small, s_big):
        a = jax.random.normal(k, (3, 2)) * 3
        w = nav.sample_disturbance(k, small, t + 1, (3, 4))
        _, s_small, r_small, *_ = step(k, s_small, a, small, disturbance=w)
        _, s_big, r_big, *_ = step(
            k,
            s_big,
            jnp.pad(a, ((0, 4), (0, 0)), constant_values=9.0),
            big,
            disturbance=jnp.pad(w, ((0, 4), (0, 0)), constant_values=9.0),
        )
        return s_small, r_small, s_big, r_big

    for t, k in enumerate(jax.random.split(key, 25)):
        s_small, r_small, s_big, r_big = both(k, t, s_small, s_big)
        np.testing.assert_allclose(s_big.agent_pos[:3], s_small.agent_pos, atol=1e-6)
        np.testing.assert_allclose(r_big[:3], r_small, atol=1e-5)
        np.testing.assert_allclose(r_big.sum(), r_small.sum(), atol=1e-4)  # the team reward
        assert np.all(np.asarray(s_big.agent_pos[3:]) == 0)


def test_observed_disturbance_equals_injected_noise():
    """With the nominal model exact, w_t = e_t - f_nom(e_{t-1}, u_{t-1}) is the injected noise."""
    params = EnvParams(max_agents=5)
    obs, state = reset(jax.random.PRNGKey(0), params, 4)
    np.testing.assert_allclose(obs.disturbance, nav.error_state(state), atol=0)  # w_0 = e_0
    for t, k in enumerate(jax.random.split(jax.random.PRNGKey(1), 10)):
        prev = state
        a = jax.random.normal(k, (5, 2))
        obs, state, *_ = step(k, state, a, params)
        nominal = dataclasses.replace(params, disturbance_std=0.0)
        _, clean, *_ = step(k, prev, a, nominal)
        w_true = nav.error_state(state) - nav.error_state(clean)
        np.testing.assert_allclose(obs.disturbance, w_true, atol=1e-6)
        # and it is the decaying process of the right scale
        assert np.all(np.asarray(obs.disturbance[4:]) == 0)


def test_explicit_disturbance_is_injected_exactly():
    params = EnvParams()
    _, state = reset(jax.random.PRNGKey(0), params, 5)
    a = jnp.zeros((5, 2))
    w = jnp.arange(20.0).reshape(5, 4) / 100
    _, clean, *_ = step(jax.random.PRNGKey(1), state, a, params, disturbance=jnp.zeros((5, 4)))
    obs, noisy, *_ = step(jax.random.PRNGKey(1), state, a, params, disturbance=w)
    np.testing.assert_allclose(nav.error_state(noisy) - nav.error_state(clean), w, atol=1e-6)
    np.testing.assert_allclose(obs.disturbance, w, atol=0)


def test_sampled_disturbance_decays():
    params = EnvParams()
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    for t in (1, 10, 24):
        w = jax.vmap(lambda k: nav.sample_disturbance(k, params, t, (4,)))(keys)
        expected = 0.1 * np.exp(-0.1 * t)
        assert abs(float(jnp.std(w)) / expected - 1) < 0.05


def test_model_mismatch_shows_up_in_the_observed_disturbance():
    params = EnvParams(nominal_mass=1.3, nominal_damping=0.2)
    assert params.has_model_mismatch and not EnvParams().has_model_mismatch
    _, state = reset(jax.random.PRNGKey(0), params, 5)
    a = jnp.ones((5, 2))
    zero = jnp.zeros((5, 4))
    obs, nxt, *_ = step(jax.random.PRNGKey(0), state, a, params, disturbance=zero)
    nom_p, nom_v = nav.physics(params.nominal, state, a)
    expected = jnp.concatenate([nxt.agent_pos - nom_p, nxt.agent_vel - nom_v], -1)
    np.testing.assert_allclose(obs.disturbance, expected, atol=1e-6)
    assert float(jnp.abs(obs.disturbance).max()) > 1e-3


def test_x64_and_float32():
    params = EnvParams()
    with jax.enable_x64(True):
        o, s = reset(jax.random.PRNGKey(0), params, 5)
        o, s, r, *_ = jax.jit(lambda s: step(jax.random.PRNGKey(1), s, jnp.ones((5, 2)), params))(s)
        assert s.agent_pos.dtype == jnp.float64 and o.ego_nodes.dtype == jnp.float64 and r.dtype == jnp.float64
    o, s = reset(jax.random.PRNGKey(0), params, 5)
    o, s, r, *_ = jax.jit(lambda s: step(jax.random.PRNGKey(1), s, jnp.ones((5, 2)), params))(s)
    assert s.agent_pos.dtype == jnp.float32 and r.dtype == jnp.float32


def test_contact_pushes_agents_apart_and_is_penalised():
    params = EnvParams(max_agents=2, num_obstacles=1)
    _, state = reset_to(params, [[0.0, 0.0], [0.06, 0.0]], [[0.5, 0.5], [-0.5, 0.5]], [[0.0, -0.08]])
    r, info = nav._rewards(params, state)  # the overlapping start: both agents touch, agent 0 the obstacle
    assert list(np.asarray(info.agent_collisions)) == [1, 1]
    assert list(np.asarray(info.obstacle_collisions)) == [True, False]
    goal_d = np.linalg.norm(np.asarray(state.agent_pos - state.goal_pos), axis=-1)
    np.testing.assert_allclose(r, [-goal_d[0] - 10, -goal_d[1] - 5], rtol=1e-5)
    _, nxt, *_ = step(jax.random.PRNGKey(0), state, jnp.zeros((2, 2)), params, disturbance=jnp.zeros((2, 4)))
    assert float(nxt.agent_pos[0, 0]) < 0 < float(nxt.agent_pos[1, 0] - 0.06)  # pushed apart
    assert float(nxt.agent_pos[0, 1]) > 0  # and away from the obstacle below
    assert float(nxt.obstacle_pos[0, 1]) == pytest.approx(-0.08)  # which never moves


def test_goal_reward():
    params = EnvParams(max_agents=1, num_obstacles=0)
    _, state = reset_to(params, [[0.2, 0.2]], [[0.2, 0.21]], np.zeros((0, 2)))
    _, _, r, _, info = step(jax.random.PRNGKey(0), state, jnp.zeros((1, 2)), params, disturbance=jnp.zeros((1, 4)))
    assert float(r[0]) == 5.0 and bool(info.goal_reached[0])


def test_speed_is_clipped_before_the_disturbance():
    params = EnvParams(max_agents=1, num_obstacles=0)
    _, state = reset_to(params, [[0.0, 0.0]], [[0.5, 0.5]], np.zeros((0, 2)))
    w = jnp.array([[0.0, 0.0, 0.5, 0.0]])
    _, nxt, *_ = step(jax.random.PRNGKey(0), state, jnp.array([[1e3, 0.0]]), params, disturbance=w)
    np.testing.assert_allclose(nxt.agent_vel, [[2.5, 0.0]], rtol=1e-6)
    np.testing.assert_allclose(nxt.agent_pos, [[0.2, 0.0]], rtol=1e-6)


def test_nan_action_is_zeroed_and_flagged():
    """A NaN or inf action acts as zero force for that agent, is flagged, and poisons no one."""
    params = EnvParams(max_agents=3, num_obstacles=0)
    _, state = reset_to(params, [[0.0, 0.0], [0.07, 0.0], [0.5, 0.5]], [[0.3, 0.3]] * 3, np.zeros((0, 2)))
    a = jnp.array([[jnp.nan, 1.0], [0.5, 0.5], [jnp.inf, 0.0]])
    obs, nxt, r, _, info = step(jax.random.PRNGKey(0), state, a, params)
    _, ref, *_ = step(jax.random.PRNGKey(0), state, jnp.array([[0.0, 0.0], [0.5, 0.5], [0.0, 0.0]]), params)
    assert list(np.asarray(info.nonfinite_action)) == [True, False, True]
    assert np.isfinite(np.asarray(nxt.agent_pos)).all() and np.isfinite(float(r.sum()))
    np.testing.assert_array_equal(nxt.agent_pos, ref.agent_pos)


@pytest.mark.parametrize(
    "bad, field",
    [
        (dict(agent_radius=-0.1), "agent_radius"),
        (dict(disturbance_std=-1.0), "disturbance_std"),
        (dict(dt=-0.1), "dt"),
        (dict(mass=0.0), "mass"),
        (dict(episode_length=0), "episode_length"),
        (dict(max_agents=0), "max_agents"),
        (dict(nominal_mass=-1.0), "nominal_mass"),
        (dict(dt=float("nan")), "dt"),
    ],
)
def test_bad_params_name_the_field(bad, field):
    with pytest.raises(ValueError, match=field):
        EnvParams(**bad)


def test_bad_arguments_name_the_argument():
    params = EnvParams(max_agents=4, num_obstacles=2)
    key = jax.random.PRNGKey(0)
    for n in (0, 5, -1):
        with pytest.raises(ValueError, match="num_agents"):
            reset(key, params, n)
    _, state = reset(key, params, 3)
    before = jax.device_get(state)
    with pytest.raises(ValueError, match="action"):
        step(key, state, jnp.zeros((3, 2)), params)
    with pytest.raises(ValueError, match="disturbance"):
        step(key, state, jnp.zeros((4, 2)), params, disturbance=jnp.zeros((4, 2)))
    jax.tree.map(np.testing.assert_array_equal, before, jax.device_get(state))  # nothing corrupted
    with pytest.raises(ValueError, match="goal_pos"):
        reset_to(params, np.zeros((3, 2)), np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="obstacle_pos"):
        reset_to(params, np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="agent_pos"):
        reset_to(params, np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="agent_pos"):
        reset_to(params, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((2, 2)))


@functools.lru_cache(maxsize=None)
def _graph_view(params):
    """A reset's observation and its jraph view of one ego, one program for every team and ego."""

    def view(key, n, ego):
        obs, _ = reset(key, params, n)
        return obs, to_graphs_tuple(obs, ego)

    return jax.jit(view)


@settings(max_examples=15, deadline=None)
@given(n=st.integers(1, 6), ego=st.integers(0, 5), seed=st.integers(0, 2**16))
def test_graphs_tuple_view_matches_dense(n, ego, seed):
    """The jraph view carries exactly the dense edges, and padding never leaks into segment sums."""
    ego = ego % n
    params = EnvParams(max_agents=6, num_obstacles=2)
    obs, g = _graph_view(params)(jax.random.PRNGKey(seed), n, ego)
    E = params.num_entities
    node_mask = np.asarray(jraph.get_node_padding_mask(g))
    edge_mask = np.asarray(jraph.get_edge_padding_mask(g))
    ent = np.asarray(g.nodes["entity"])
    assert node_mask.sum() == int(obs.node_mask.sum()) and set(ent[node_mask]) == set(np.flatnonzero(obs.node_mask))
    pairs = {(ent[s], ent[r]) for s, r, m in zip(np.asarray(g.senders), np.asarray(g.receivers), edge_mask) if m}
    assert pairs == set(zip(*np.nonzero(np.asarray(obs.adj))))
    # degree by segment sum over real edges equals the dense degree
    deg = jax.ops.segment_sum(jnp.asarray(edge_mask, jnp.float32), g.receivers, E + 1)
    np.testing.assert_array_equal(np.asarray(deg)[node_mask], np.asarray(obs.adj).sum(0)[ent[node_mask]])
    ego_graph = np.concatenate([np.asarray(obs.ego_nodes[ego]), np.asarray(obs.node_type)[:, None]], axis=-1)
    np.testing.assert_array_equal(np.asarray(g.nodes["features"])[node_mask], ego_graph[ent[node_mask]])
