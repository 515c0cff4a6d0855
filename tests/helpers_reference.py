"""Independent implementations the tests check the library against.

None of this is used by the library: each is a second way of computing what a library function
computes (or a view the library does not need), kept here so that the tests can compare the two.

* The LRU / stable SSM over a whole sequence with ``jax.lax.associative_scan`` and episode-start
  resets (``sequence``), and one step at a time (``step``), against the policy's ``state_update``
  scanned over time and the memoryless readouts of ``mad_gnn.lru``.
* ``dense_to_edges``: the edge list of a dense graph, for the ``jraph`` segment reference of the
  dense graph layers (``mad_gnn.gnn``).
* ``to_graphs_tuple``: a navigation observation's ego graph as a padded ``jraph.GraphsTuple``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import jraph
import numpy as np

from envs.system import GraphObs
from mad_gnn.lru import LRU, StableSSM

# --------------------------------------------------------------------------------------------
# LRU and stable SSM: sequence mode (associative scan) and step mode


def reset_binary_op(left, right):
    """Associative operator of ``xi_t = a_t xi_{t-1} + b_t``: composition of affine maps."""
    a_l, b_l = left
    a_r, b_r = right
    return a_r * a_l, a_r * b_l + b_r


def _lru_states(lru: LRU, z, resets=None, xi0=None):
    """The LRU's states over the leading (time) axis of ``z (T, ..., in_dim)`` by associative scan.

    ``resets``: optional ``(T,)`` (or broadcastable to ``(T, ...)``) bool; where true the state
    restarts from zero at that step (episode start), before ``z_t`` enters. ``xi0``: optional
    state ``(..., N)`` before step 0 (ignored where ``resets[0]``). Returns ``xi (T, ..., N)``.
    """
    bu = lru._input(z)  # (T, ..., N)
    lam = jnp.broadcast_to(lru.eigenvalues(), bu.shape)
    if resets is not None:
        r = jnp.asarray(resets, bool)
        r = r.reshape(r.shape + (1,) * (bu.ndim - r.ndim))
        lam = jnp.where(r, jnp.zeros_like(lam), lam)
    if xi0 is not None:
        bu = bu.at[0].add(lam[0] * xi0)
    _, xi = jax.lax.associative_scan(reset_binary_op, (lam, bu), axis=0)
    return xi


def _sequence(module, z, resets=None, xi0=None):
    """``(xi (T, ..., N), y)``: ``y`` the LRU's ``Re(C xi) + D z`` or the SSM's output."""
    if isinstance(module, StableSSM):
        xi = _lru_states(module.lru, z, resets, xi0)
        return xi, module.readout(xi, z)
    xi = _lru_states(module, z, resets, xi0)
    return xi, module.output(xi, z)


def _step(module, xi, z):
    """One step: ``xi (..., N)`` complex, ``z (..., in_dim)`` -> ``(xi_t, y_t)``."""
    xi = module.state_update(xi, z)
    return xi, (module.readout(xi, z) if isinstance(module, StableSSM) else module.output(xi, z))


def init(model, key, z):
    """``model.init`` (an ``LRU`` or ``StableSSM``) from a sequence ``z (T, ..., in_dim)``."""
    return model.init(key, z, method=_sequence)


def sequence(model, variables, z, resets=None, xi0=None):
    """Sequence mode of ``model`` (associative scan over the leading time axis): ``(xi, y)``."""
    return model.apply(variables, z, resets, xi0, method=_sequence)


def step(model, variables, xi, z):
    """Step mode of ``model``: ``(xi_t, y_t)`` from ``xi_{t-1}`` and ``z_t``."""
    return model.apply(variables, xi, z, method=_step)


# --------------------------------------------------------------------------------------------
# graphs as edge lists


def dense_to_edges(adj, node_mask, edge_feats=None, self_loops: bool = False):
    """Edge list (senders, receivers, edge features) of the *active* part of a dense graph.

    Not jittable (the number of edges is data). Nodes are renumbered ``0..n_active-1`` in their
    original order; returns ``(index, senders, receivers, e)`` where ``index`` are the original
    indices of the active nodes.
    """
    adj = np.asarray(adj, bool)
    node_mask = np.asarray(node_mask, bool)
    index = np.nonzero(node_mask)[0]
    sub = adj[np.ix_(index, index)]
    if self_loops:
        sub = sub | np.eye(len(index), dtype=bool)
    receivers, senders = np.nonzero(sub)
    e = None
    if edge_feats is not None:
        ef = np.asarray(edge_feats)
        if ef.ndim == 2:
            ef = ef[..., None]
        e = ef[np.ix_(index, index)][receivers, senders]
    return (
        index,
        jnp.asarray(senders, jnp.int32),
        jnp.asarray(receivers, jnp.int32),
        (None if e is None else jnp.asarray(e)),
    )


def to_graphs_tuple(obs: GraphObs, ego: int | jax.Array, node_features: Any = None):
    """The ego graph of agent ``ego`` of a navigation observation as a padded ``jraph.GraphsTuple``.

    Graph 0 holds the active entities and the edges between them; graph 1 is jraph's padding
    graph: the inactive entities, plus one extra node that every unused edge slot points at, so
    ``jraph.get_node_padding_mask``/``get_edge_padding_mask`` separate padding exactly and
    padding can never leak into segment ops. Shapes are static (E + 1 nodes, E * E edges).
    ``nodes`` is a dict with ``features`` (E + 1, 7) and ``entity`` (the original entity index,
    -1 for the extra node); ``edges`` holds the distance ``d``.
    """
    feats = node_features
    if feats is None:
        feats = jnp.concatenate([obs.ego_nodes[ego], obs.node_type.astype(obs.nodes.dtype)[:, None]], axis=-1)
    E = obs.node_mask.shape[0]
    order = jnp.argsort(~obs.node_mask, stable=True)  # active entities first, original order kept
    rank = jnp.argsort(order)  # entity index -> node index
    n_active = obs.node_mask.sum()
    snd, rcv = jnp.meshgrid(jnp.arange(E), jnp.arange(E), indexing="ij")
    snd, rcv = snd.reshape(-1), rcv.reshape(-1)
    valid = obs.adj.reshape(-1)
    edge_order = jnp.argsort(~valid, stable=True)
    valid_sorted = valid[edge_order]
    senders = jnp.where(valid_sorted, rank[snd[edge_order]], E)
    receivers = jnp.where(valid_sorted, rank[rcv[edge_order]], E)
    dist = jnp.where(valid_sorted, obs.edges[..., 0].reshape(-1)[edge_order], 0.0)
    nodes = {
        "features": jnp.concatenate([feats[order], jnp.zeros((1, feats.shape[-1]), feats.dtype)]),
        "entity": jnp.concatenate([order, jnp.array([-1])]).astype(jnp.int32),
    }
    n_edge = valid.sum()
    return jraph.GraphsTuple(
        nodes=nodes,
        edges={"d": dist[:, None]},
        senders=senders.astype(jnp.int32),
        receivers=receivers.astype(jnp.int32),
        n_node=jnp.stack([n_active, E + 1 - n_active]).astype(jnp.int32),
        n_edge=jnp.stack([n_edge, E * E - n_edge]).astype(jnp.int32),
        globals=None,
    )
