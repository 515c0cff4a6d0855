"""The power grid's large-network mode (``PowerGridParams.neighbour_capacity = K > 0``): the lines
are per-bus lists, every step's physics, averaging and graph read them in O(A K), and it is the
dense grid to float32 rounding; a bus with more lines than K is counted, never dropped in silence."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import power_grid as pg
from mad_gnn.conformance import check_conformance

N = 40
SCENARIOS = {
    "nominal": {},
    "line trips": {"num_line_trips": 2},
    "trips, telemetry": {"num_line_trips": 2, "breaker_telemetry": True},
    "DAI, a power step": {"base_integral_gain": 0.5, "power_step": 0.1},
    "inertia off": {"nominal_inertia_scale": 0.8},
}


def episode(params, key, steps=10):
    obs, state = pg.reset(key, params, N)

    def body(s, k):
        a = 0.3 * jax.random.normal(k, (N, 1))
        o, s, r, _, info = pg.step(k, s, a, params)
        return s, (s.delta, s.omega, s.integral, r, s.disturbance, o.nodes, info)

    return obs, jax.lax.scan(body, state, jax.random.split(key, steps))[1]


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_an_episode_is_the_dense_one(scenario):
    dense = pg.PowerGridParams(max_agents=N, episode_length=10, **SCENARIOS[scenario])
    lists = dense.replace(neighbour_capacity=16)
    key = jax.random.PRNGKey(1)
    _, a = jax.jit(lambda k: episode(dense, k))(key)
    obs, b = jax.jit(lambda k: episode(lists, k))(key)
    assert obs.adj is None and obs.edges is None
    for x, y in zip(a[:6], b[:6]):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), atol=1e-5, rtol=1e-5)
    assert a[6].line_overflow is None and int(b[6].line_overflow.sum()) == 0


def test_the_lists_hold_the_dense_graph():
    """The lists name exactly the model's lines of each bus, with the dense edge features; with a
    radius graph the observation stays dense and its lists are read off it."""
    dense = pg.PowerGridParams(max_agents=N, num_line_trips=2, breaker_telemetry=True)
    lists = dense.replace(neighbour_capacity=16)
    key = jax.random.PRNGKey(4)
    od, _ = pg.reset(key, dense, N)
    ol, state = pg.reset(key, lists, N)
    nb = jax.device_get(ol.neighbours)
    adj, edges = np.asarray(od.adj), np.asarray(od.edges)
    for i in range(N):
        got = nb.index[i][nb.valid[i]]
        assert sorted(got.tolist()) == np.flatnonzero(adj[i]).tolist()
        np.testing.assert_allclose(nb.edges[i][nb.valid[i]], edges[i, got], atol=1e-6)
    assert (edges[..., 0][adj] == 0).any()  # a tripped line: in G_c, with the plant's b = 0 (telemetry)
    radius = pg.observe(state, lists.replace(comm_graph="radius"))
    assert radius.adj is not None and radius.neighbours is not None


def test_lines_beyond_the_capacity_are_counted():
    """Lists of 2 lines per bus on grids whose buses have more: the lines left out are counted per
    step, in the episode metric, and in the graph's overflow."""
    params = pg.PowerGridParams(max_agents=N, episode_length=3, neighbour_capacity=2)
    obs, (*_, info) = jax.jit(lambda k: episode(params, k, steps=3))(jax.random.PRNGKey(0))
    full = pg.make_grid(jax.random.split(jax.random.PRNGKey(0))[0], params.replace(neighbour_capacity=0), N)
    left_out = np.maximum(np.asarray((full.b_nom > 0).sum(1)) - 2, 0)
    assert left_out.sum() > 0
    np.testing.assert_array_equal(np.asarray(info.line_overflow[0]), left_out)
    np.testing.assert_array_equal(np.asarray(obs.neighbours.overflow), left_out)
    metrics = pg.PowerGrid().episode_metrics(info, N)
    assert float(metrics["line_overflow"]) == float(left_out.sum())


def test_the_list_mode_meets_the_protocol():
    params = pg.PowerGridParams(max_agents=12, neighbour_capacity=12, base_integral_gain=0.5)
    check_conformance(pg.PowerGrid(), params, sizes=(1, 5, 12))


def test_line_flows_on_lists_are_the_matrix_ones():
    key = jax.random.PRNGKey(2)
    grid = pg.make_grid(key, pg.PowerGridParams(max_agents=N, neighbour_capacity=16), N)
    delta = jax.random.normal(key, (N,))
    np.testing.assert_allclose(
        np.asarray(pg.line_flows(delta, grid.lines.model())), np.asarray(pg.line_flows(delta, grid.b_nom)), atol=1e-5
    )
    assert isinstance(grid.model_couplings(), pg.Couplings) and jnp.shape(grid.b_nom) == (N, N)
