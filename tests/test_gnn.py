"""Graph layers: dense masked attention vs the jraph segment reference, padding, zero preservation,
the magnitude-GNN gain bound, equivariance, jit/vmap."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.neighbours import from_adjacency
from mad_gnn.gnn import (
    DirectionGNN,
    MagnitudeGNN,
    edge_mask,
    ego_readout,
    magnitude_gnn_gain_bound,
    masked_mean,
    masked_softmax,
)
from tests.helpers_reference import dense_to_edges

E_MAX = 12  # every random graph is padded to this many nodes, so each function compiles once
# Tests run small programs: XLA's backend optimisation level 0 halves compile time.
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
HYP = dict(max_examples=20, deadline=None, derandomize=True)


def random_graph(seed, n_active, radius=0.8, e_max=E_MAX, feat=6, egos=3, garbage=True):
    """A padded random geometric graph: positions in [-1, 1]^2, edges for 0 < d < radius."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-1, 1, (e_max, 2))
    mask = np.zeros(e_max, bool)
    mask[rng.permutation(e_max)[:n_active]] = True
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    adj = (d > 0) & (d < radius) & mask[:, None] & mask[None, :]
    dist = np.where(adj, d, 0.0).astype(np.float32)
    x = rng.normal(size=(egos, e_max, feat)).astype(np.float32)
    if garbage:  # padded slots hold garbage: it must never leak
        x[:, ~mask] = 1e3 * rng.normal(size=(egos, (~mask).sum(), feat))
    else:
        x[:, ~mask] = 0.0
    types = rng.integers(0, 3, e_max).astype(np.int32)
    return dict(
        x=jnp.asarray(x), types=jnp.asarray(types), dist=jnp.asarray(dist), adj=jnp.asarray(adj), mask=jnp.asarray(mask)
    )


def padded_edges(g, self_loops=False, with_dist=True):
    """Unpadded graph as a fixed-size edge list: active nodes first, one dummy node (index n)
    takes every unused edge slot, so one jit compilation serves every graph."""
    index, snd, rcv, e = dense_to_edges(g["adj"], g["mask"], g["dist"] if with_dist else None, self_loops)
    slots = E_MAX * E_MAX + E_MAX
    n = len(index)
    pad = slots - len(snd)
    snd = jnp.concatenate([snd, jnp.full(pad, E_MAX, jnp.int32)])
    rcv = jnp.concatenate([rcv, jnp.full(pad, E_MAX, jnp.int32)])
    e = jnp.zeros((slots, 1)) if e is None else jnp.concatenate([e, jnp.zeros((pad, 1))])
    take = np.concatenate([index, np.full(E_MAX + 1 - n, index[0] if n else 0)])
    return take, n, snd, rcv, e


@pytest.fixture(scope="module")
def direction_gnn():
    g = random_graph(0, 8)
    model = DirectionGNN()
    # jitted: op by op is slower
    params = fast_jit(model.init)(jax.random.PRNGKey(0), g["x"], g["types"], g["dist"], g["adj"], g["mask"])
    raw = lambda p, g: model.apply(p, g["x"], g["types"], g["dist"], g["adj"], g["mask"])
    dense = fast_jit(raw)
    dense.raw = raw
    segment = fast_jit(lambda p, x, t, e, s, r, o=None: model.apply(p, x, t, e, s, r, o, method=DirectionGNN.segment))
    dense.scene = fast_jit(
        lambda p, g, o: model.apply(p, g["x"][0], g["types"], g["dist"], g["adj"], g["mask"], offset=o)
    )
    return model, params, dense, segment


@pytest.fixture(scope="module")
def magnitude_gnn():
    g = random_graph(0, 8)
    out = {}
    for loops in (True, False, "normalized"):
        model = MagnitudeGNN(
            features=(16, 16), heads=2, self_loops=bool(loops), degree_normalized=loops == "normalized"
        )
        params = fast_jit(model.init)(jax.random.PRNGKey(1), g["x"][0, :, :4], g["adj"], g["mask"])
        raw = lambda p, w, adj, mask, model=model: model.apply(p, w, adj, mask)
        dense = fast_jit(raw)
        dense.raw = raw
        segment = fast_jit(lambda p, w, s, r, model=model: model.apply(p, w, s, r, method=MagnitudeGNN.segment))
        out[loops] = (model, params, dense, segment)
    return out


def test_masked_softmax_is_convex_and_finite():
    logits = jnp.array([[1e30, -1e30, jnp.nan, 3.0], [1.0, 2.0, 3.0, 4.0], [5.0, 5.0, 5.0, 5.0]])
    mask = jnp.array([[True, True, True, False], [False, True, True, False], [False, False, False, False]])
    a = masked_softmax(logits, mask)
    assert np.isfinite(np.asarray(a)).all()
    np.testing.assert_allclose(a.sum(-1), [1.0, 1.0, 0.0], atol=1e-6)
    assert (np.asarray(a)[~np.asarray(mask)] == 0).all()
    np.testing.assert_allclose(a[1, 1:3], jax.nn.softmax(jnp.array([2.0, 3.0])), rtol=1e-6)


@settings(**HYP)
@given(n_active=st.integers(1, E_MAX), seed=st.integers(0, 2**31 - 1))
def test_direction_gnn_dense_matches_segment_reference(direction_gnn, n_active, seed):
    model, params, dense, segment = direction_gnn
    g = random_graph(seed, n_active)
    out = np.asarray(dense(params, g))
    take, n, snd, rcv, e = padded_edges(g)
    index = take[:n]
    for ego in range(g["x"].shape[0]):
        ref = segment(params, g["x"][ego][take], g["types"][take], e, snd, rcv)[:n]
        np.testing.assert_allclose(out[ego][index], ref, atol=2e-5, rtol=2e-5)
    assert (out[:, ~np.asarray(g["mask"])] == 0).all()  # padded nodes output nothing


@settings(**HYP)
@given(n_active=st.integers(1, E_MAX), seed=st.integers(0, 2**31 - 1))
def test_scene_gnn_dense_matches_segment_reference(direction_gnn, n_active, seed):
    """Scene mode: one graph, messages ``j -> i`` read ``x_j - offset_i``. The dense path folds
    the offset into an (E, H) correction; the jraph reference forms ``x_j - offset_i`` on every
    edge of the unpadded edge list."""
    model, params, dense, segment = direction_gnn
    g = random_graph(seed, n_active)
    x, offset = g["x"][0], g["x"][1]
    out = np.asarray(dense.scene(params, g, offset))
    take, n, snd, rcv, e = padded_edges(g)
    ref = segment(params, x[take], g["types"][take], e, snd, rcv, offset[take])[:n]
    np.testing.assert_allclose(out[take[:n]], ref, atol=2e-5, rtol=2e-5)
    assert (out[~np.asarray(g["mask"])] == 0).all()
    # the offset is used: with a zero offset the result differs wherever a node has a neighbour
    if np.asarray(g["adj"]).any():
        assert np.abs(np.asarray(dense.scene(params, g, jnp.zeros_like(offset))) - out).max() > 1e-4


@settings(**{**HYP, "max_examples": 12})
@given(
    n_active=st.integers(1, E_MAX),
    seed=st.integers(0, 2**31 - 1),
    loops=st.sampled_from([True, False, "normalized"]),
    radius=st.sampled_from([0.8, 1.5]),
)
def test_magnitude_gnn_dense_matches_segment_reference(magnitude_gnn, n_active, seed, loops, radius):
    """With and without self loops, and with degree-normalized values (self loops on)."""
    model, params, dense, segment = magnitude_gnn[loops]
    g = random_graph(seed, n_active, radius=radius)
    w = g["x"][0, :, :4]
    out = np.asarray(dense(params, w, g["adj"], g["mask"]))
    take, n, snd, rcv, _ = padded_edges(g, self_loops=bool(loops), with_dist=False)
    ref = segment(params, w[take], snd, rcv)[:n]
    np.testing.assert_allclose(out[take[:n]], ref, atol=2e-5, rtol=2e-5)
    assert (out[~np.asarray(g["mask"])] == 0).all()


def _embed(g, extra, seed):
    """The same graph with ``extra`` padded nodes (holding garbage) appended."""
    rng = np.random.default_rng(seed)
    e = g["mask"].shape[0]
    n = e + extra
    x = np.concatenate([np.asarray(g["x"]), 50 * rng.normal(size=g["x"].shape[:1] + (extra, g["x"].shape[-1]))], 1)
    adj = np.zeros((n, n), bool)
    adj[:e, :e] = np.asarray(g["adj"])
    adj[e:, :] = adj[:, e:] = True  # edges to and from padded nodes must be ignored
    dist = np.zeros((n, n), np.float32)
    dist[:e, :e] = np.asarray(g["dist"])
    dist[:, e:] = 0.3
    mask = np.concatenate([np.asarray(g["mask"]), np.zeros(extra, bool)])
    types = np.concatenate([np.asarray(g["types"]), np.full(extra, 2, np.int32)])
    return dict(
        x=jnp.asarray(x, jnp.float32),
        types=jnp.asarray(types),
        dist=jnp.asarray(dist),
        adj=jnp.asarray(adj),
        mask=jnp.asarray(mask),
    )


def test_padding_does_not_change_outputs(direction_gnn, magnitude_gnn):
    model, params, _, _ = direction_gnn
    g = random_graph(3, 7, e_max=9)
    big = _embed(g, 5, 4)
    run = fast_jit(lambda g: model.apply(params, g["x"], g["types"], g["dist"], g["adj"], g["mask"]))
    small_out, big_out = run(g), run(big)
    np.testing.assert_allclose(big_out[:, :9], small_out, atol=1e-5)
    assert (np.asarray(big_out[:, 9:]) == 0).all()
    np.testing.assert_allclose(masked_mean(big_out, big["mask"]), masked_mean(small_out, g["mask"]), atol=1e-5)
    mmodel, mparams, _, _ = magnitude_gnn[True]
    z_small = mmodel.apply(mparams, g["x"][0, :, :4], g["adj"], g["mask"])
    z_big = mmodel.apply(mparams, big["x"][0, :, :4], big["adj"], big["mask"])
    np.testing.assert_allclose(z_big[:9], z_small, atol=1e-5)


def test_ego_readout_picks_each_agents_own_node():
    h = jnp.arange(3 * 5 * 2).reshape(3, 5, 2)
    np.testing.assert_array_equal(ego_readout(h, jnp.arange(3)), np.stack([h[i, i] for i in range(3)]))
    np.testing.assert_array_equal(ego_readout(h, jnp.array([2, 0, 1])), np.stack([h[0, 2], h[1, 0], h[2, 1]]))


def test_edge_mask_excludes_padded_and_adds_self_loops():
    adj = jnp.ones((3, 3), bool)
    mask = jnp.array([True, False, True])
    m = np.asarray(edge_mask(adj & ~jnp.eye(3, dtype=bool), mask, self_loops=True))
    np.testing.assert_array_equal(m, [[1, 0, 1], [0, 0, 0], [1, 0, 1]])


def _scale_params(params, factor):
    return jax.tree_util.tree_map(lambda p: p * factor, params)


@settings(**HYP)
@given(
    n_active=st.integers(1, E_MAX),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([1.0, 5.0, 30.0]),
    loops=st.booleans(),
)
def test_magnitude_gnn_zero_in_zero_out_and_gain_bound(magnitude_gnn, n_active, seed, scale, loops):
    model, params, dense, _ = magnitude_gnn[loops]
    params = _scale_params(params, scale)  # adversarially large weights included
    g = random_graph(seed, n_active, radius=1.5)
    z0 = dense(params, jnp.zeros((E_MAX, 4)), g["adj"], g["mask"])
    assert (np.asarray(z0) == 0).all()  # Phi(0) = 0 exactly
    max_deg = int(np.asarray(g["adj"]).sum(1).max())
    bound = float(magnitude_gnn_gain_bound(params["params"], max_deg, loops, heads=2))
    w = g["x"][0, :, :4] * g["mask"][:, None]
    z = dense(params, w, g["adj"], g["mask"])
    assert float(jnp.linalg.norm(z)) <= bound * float(jnp.linalg.norm(w)) * (1 + 1e-5) + 1e-6


def test_gain_bound_needs_the_degree_factor(magnitude_gnn):
    """A star graph whose leaves all attend to the hub: ||A~ X|| ~ sqrt(deg) ||X||, so the sqrt(c)
    factor in the bound is necessary, and the bound holds."""
    model, params, dense, _ = magnitude_gnn[True]
    e = E_MAX
    adj = np.zeros((e, e), bool)
    adj[0, 1:] = adj[1:, 0] = True
    w = np.zeros((e, 4), np.float32)
    w[0] = [1.0, -2.0, 0.5, 3.0]
    mask = jnp.ones(e, bool)
    z = dense(params, jnp.asarray(w), jnp.asarray(adj), mask)
    bound = magnitude_gnn_gain_bound(params["params"], e - 1, True, heads=2)
    assert float(jnp.linalg.norm(z)) <= float(bound) * float(np.linalg.norm(w))


@settings(**HYP)
@given(n_active=st.integers(1, E_MAX), seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([1.0, 5.0, 30.0]))
def test_degree_normalized_gain_bound_holds_on_every_graph(magnitude_gnn, n_active, seed, scale):
    """With degree-normalized values the bound has no degree factor, on dense random graphs and on the
    star graph that needs the factor without the normalization."""
    model, params, dense, _ = magnitude_gnn["normalized"]
    params = _scale_params(params, scale)
    bound = float(magnitude_gnn_gain_bound(params["params"], None, True, heads=2, degree_normalized=True))
    g = random_graph(seed, n_active, radius=1.5)
    w = g["x"][0, :, :4] * g["mask"][:, None]
    z = dense(params, w, g["adj"], g["mask"])
    assert float(jnp.linalg.norm(z)) <= bound * float(jnp.linalg.norm(w)) * (1 + 1e-5) + 1e-6
    e = E_MAX
    adj = np.zeros((e, e), bool)
    adj[0, 1:] = adj[1:, 0] = True
    hub = np.zeros((e, 4), np.float32)
    hub[0] = [1.0, -2.0, 0.5, 3.0]
    z = dense(params, jnp.asarray(hub), jnp.asarray(adj), jnp.ones(e, bool))
    assert float(jnp.linalg.norm(z)) <= bound * float(np.linalg.norm(hub)) * (1 + 1e-5)


def test_permutation_equivariance(direction_gnn, magnitude_gnn):
    model, params, dense, _ = direction_gnn
    g = random_graph(7, 10, garbage=False)
    perm = np.random.default_rng(0).permutation(E_MAX)
    gp = dict(
        x=g["x"][:, perm],
        types=g["types"][perm],
        dist=g["dist"][perm][:, perm],
        adj=g["adj"][perm][:, perm],
        mask=g["mask"][perm],
    )
    np.testing.assert_allclose(dense(params, gp), dense(params, g)[:, perm], atol=1e-5)
    mmodel, mparams, mdense, _ = magnitude_gnn[True]
    w = g["x"][0, :, :4]
    np.testing.assert_allclose(
        mdense(mparams, w[perm], gp["adj"], gp["mask"]), mdense(mparams, w, g["adj"], g["mask"])[perm], atol=1e-5
    )


def test_jit_and_vmap_over_graphs(direction_gnn, magnitude_gnn):
    model, params, dense, _ = direction_gnn
    gs = [random_graph(s, 4 + s) for s in range(3)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *gs)
    out = fast_jit(jax.vmap(dense.raw, in_axes=(None, 0)))(params, batch)
    for i, g in enumerate(gs):
        np.testing.assert_allclose(out[i], dense(params, g), atol=1e-5)
    mmodel, mparams, mdense, _ = magnitude_gnn[False]
    zb = fast_jit(jax.vmap(mdense.raw, in_axes=(None, 0, 0, 0)))(
        mparams, batch["x"][:, 0, :, :4], batch["adj"], batch["mask"]
    )
    np.testing.assert_allclose(zb[1], mdense(mparams, gs[1]["x"][0, :, :4], gs[1]["adj"], gs[1]["mask"]), atol=1e-5)


def test_magnitude_gnn_has_no_biases_or_norms(magnitude_gnn):
    _, params, _, _ = magnitude_gnn[True]
    names = {"/".join(str(k.key) for k in path) for path, _ in jax.tree_util.tree_leaves_with_path(params)}
    assert all(n.endswith("kernel") for n in names), names


# --------------------------------------------------------------------------------------------
# the neighbour-list path


def neighbour_lists(g, capacity):
    return from_adjacency(g["adj"], g["dist"][..., None], capacity)


@settings(**HYP)
@given(n_active=st.integers(1, E_MAX), seed=st.integers(0, 2**31 - 1), radius=st.sampled_from([0.5, 1.5]))
def test_direction_gnn_neighbour_lists_match_dense(direction_gnn, n_active, seed, radius):
    """Scene mode on K = E - 1 neighbour lists (every graph fits) equals the dense path; a node's list
    in another order, or with padding entries pointing anywhere, changes nothing."""
    model, params, dense, _ = direction_gnn
    g = random_graph(seed, n_active, radius=radius)
    x, offset = g["x"][0], g["x"][1]
    out = np.asarray(dense.scene(params, g, offset))
    nb = neighbour_lists(g, E_MAX - 1)
    perm = np.random.default_rng(seed).permutation(E_MAX - 1)
    index = jnp.where(nb.valid[:, perm], nb.index[:, perm], (seed % E_MAX))  # padding points at some node

    def sparse(p, index, valid, edges):
        return model.apply(p, x, g["types"], edges, index, valid, g["mask"], offset, method=DirectionGNN.neighbours)

    got = np.asarray(fast_jit(sparse)(params, index, nb.valid[:, perm], nb.edges[:, perm]))
    np.testing.assert_allclose(got, out, atol=2e-5, rtol=2e-5)


@settings(**HYP)
@given(
    n_active=st.integers(1, E_MAX), seed=st.integers(0, 2**31 - 1), loops=st.sampled_from([True, False, "normalized"])
)
def test_magnitude_gnn_neighbour_lists_match_dense(magnitude_gnn, n_active, seed, loops):
    model, params, dense, _ = magnitude_gnn[loops]
    g = random_graph(seed, n_active, radius=1.5)
    w = g["x"][0, :, :4]
    out = np.asarray(dense(params, w, g["adj"], g["mask"]))
    nb = neighbour_lists(g, E_MAX - 1)
    got = fast_jit(lambda p, i, v: model.apply(p, w, i, v, g["mask"], method=MagnitudeGNN.neighbours))(
        params, nb.index, nb.valid
    )
    np.testing.assert_allclose(np.asarray(got), out, atol=2e-5, rtol=2e-5)


def test_neighbour_lists_report_what_they_cannot_hold():
    g = random_graph(3, E_MAX, radius=3.0, garbage=False)  # every active pair linked
    degree = np.asarray(g["adj"]).sum(1)
    nb = neighbour_lists(g, 4)
    np.testing.assert_array_equal(np.asarray(nb.overflow), np.maximum(degree - 4, 0))
    np.testing.assert_array_equal(np.asarray(nb.valid).sum(1), np.minimum(degree, 4))
    assert (np.asarray(nb.index)[~np.asarray(nb.valid)] == -1).all()
