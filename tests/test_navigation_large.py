"""Navigation's large-network mode (``EnvParams.neighbour_capacity > 0``): nothing of a step costs
E^2, and it is the dense scenario to float32 rounding. The reset places every disk where the dense
reset does, contacts read from cells give the dense contact forces, collisions and rewards, the
neighbour lists hold the dense graph's links, and what no list or cell could hold is counted."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import navigation as nav
from mad_gnn.conformance import check_conformance

N = 40
DENSE = nav.constant_density(nav.EnvParams(), N).replace(episode_length=12)
LISTS = DENSE.replace(neighbour_capacity=48)


def run(params, key, actions, state=None):
    """An episode under the given actions: (states, rewards, infos), from ``reset`` or ``state``."""
    if state is None:
        _, state = nav.reset(key, params, N)

    def body(s, x):
        k, a = x
        _, s, r, _, info = nav.step(k, s, a, params)
        return s, (s, r, info)

    keys = jax.random.split(key, actions.shape[0])
    return state, jax.lax.scan(body, state, (keys, actions))[1]


def test_the_reset_places_every_disk_as_the_dense_one():
    for seed in range(3):
        key = jax.random.PRNGKey(seed)
        a = jax.jit(lambda k: nav.reset(k, DENSE, N)[1])(key)
        b = jax.jit(lambda k: nav.reset(k, LISTS, N)[1])(key)
        for name in ("agent_pos", "goal_pos", "obstacle_pos"):
            np.testing.assert_array_equal(np.asarray(getattr(b, name)), np.asarray(getattr(a, name)))


@pytest.mark.parametrize("crowded", [False, True])
def test_an_episode_is_the_dense_one(crowded):
    """Strong random pushes (and, crowded, the agents started in overlapping rows, every one in
    contact): the states, rewards and collision counts of the list mode are the dense ones."""
    key = jax.random.PRNGKey(7)
    actions = 3.0 * jax.random.normal(key, (DENSE.episode_length, N, 2))
    state = None
    if crowded:
        rows = np.stack(np.meshgrid(np.arange(8), np.arange(5)), -1).reshape(-1, 2) * 0.09 - 0.3
        goals = np.asarray(nav.reset(key, DENSE, N)[1].goal_pos)
        obstacles = np.array(nav.reset(key, DENSE, N)[1].obstacle_pos)
        obstacles[0] = rows[3] + [0.0, 0.06]  # an obstacle inside the crowd
        state = nav.reset_to(DENSE, rows, goals, obstacles)[1]
    _, (sa, ra, ia) = jax.jit(lambda k, a: run(DENSE, k, a, state))(key, actions)
    _, (sb, rb, ib) = jax.jit(lambda k, a: run(LISTS, k, a, state))(key, actions)
    if crowded:
        assert int(ia.agent_collisions[0].sum()) > 60 and bool(ia.obstacle_collisions[0].any())
    else:
        assert int(ia.agent_collisions.sum()) > 0  # the pushes bring some agents into contact
    np.testing.assert_allclose(np.asarray(sb.agent_pos), np.asarray(sa.agent_pos), atol=2e-5)
    np.testing.assert_allclose(np.asarray(sb.agent_vel), np.asarray(sa.agent_vel), atol=2e-4)
    np.testing.assert_allclose(np.asarray(rb), np.asarray(ra), atol=1e-4)
    np.testing.assert_array_equal(np.asarray(ib.agent_collisions), np.asarray(ia.agent_collisions))
    np.testing.assert_array_equal(np.asarray(ib.obstacle_collisions), np.asarray(ia.obstacle_collisions))
    assert ia.contact_overflow is None and int(ib.contact_overflow.sum()) == 0


def test_the_lists_hold_the_dense_graph():
    """Without overflow, the list mode's observation has no dense graph, and its lists name exactly
    the senders of the dense adjacency, with their distances as edges."""
    key = jax.random.PRNGKey(3)
    _, state = nav.reset(key, DENSE, N)
    dense, lists = nav.observe(state, DENSE), nav.observe(state, LISTS)
    assert lists.adj is None and lists.edges is None
    nb = jax.device_get(lists.neighbours)
    assert int(nb.overflow.sum()) == 0
    adj, edges = np.asarray(dense.adj), np.asarray(dense.edges[..., 0])
    for i in range(adj.shape[0]):
        got = nb.index[i][nb.valid[i]]
        assert sorted(got.tolist()) == np.flatnonzero(adj[i]).tolist()
        np.testing.assert_allclose(nb.edges[i][nb.valid[i], 0], edges[i, got], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(lists.in_degree()), np.asarray(dense.in_degree()))


def test_a_pile_beyond_the_contact_cells_is_counted():
    """Forty agents on one spot: more colliders than a row of contact cells reads. The step says how
    many it left unread, and the episode metric carries it."""
    pile = np.zeros((N, 2)) + np.linspace(0, 1e-3, N)[:, None]
    base = nav.reset(jax.random.PRNGKey(0), LISTS, N)[1]
    state = nav.reset_to(LISTS, pile, np.asarray(base.goal_pos), np.asarray(base.obstacle_pos))[1]
    _, (_, _, info) = run(LISTS, jax.random.PRNGKey(0), jnp.zeros((1, N, 2)), state)
    assert int(info.contact_overflow.sum()) > 0
    metrics = nav.Navigation().episode_metrics(info, N)
    assert float(metrics["contact_overflow"]) == float(info.contact_overflow[0].sum())


def test_the_list_mode_meets_the_protocol():
    params = nav.constant_density(nav.EnvParams(), 12).replace(neighbour_capacity=16)
    check_conformance(nav.Navigation(), params, sizes=(1, 5, 12))


def test_the_ego_graph_needs_the_dense_one():
    from mad_gnn.config import PolicyConfig
    from mad_gnn.policy import make_policy

    policy = make_policy(PolicyConfig(graph="ego"), nav.spec(LISTS))
    params = policy.init(jax.random.PRNGKey(0))
    obs = nav.reset(jax.random.PRNGKey(0), LISTS, N)[0]
    with pytest.raises(ValueError, match="neighbour_capacity 0"):
        policy.step(params, policy.initial_carry(), obs)
