"""Graph layers of the MAD-GNN policy (paper, Methodology: eqs. ``policy_param``--``direction_output``).

Two graph networks appear in the policy:

* ``DirectionGNN`` -- the GNN ``Phi(X_t; S_c, theta_2)`` of eq. ``direction_output`` that embeds the
  observations for the direction term (and, with separate parameters, the critic). It follows
  InforMARL (Nayak et al., 2023): an entity-type embedding concatenated with the node features and
  the edge distance feeds a message MLP summed over neighbours, followed by UniMP /
  TransformerConv attention layers (Shi et al., 2020; paper eq. ``gnn_forward``) with a root (skip)
  weight and the edge feature in keys and values.

* ``MagnitudeGNN`` -- the zero-preserving GNN ``z_t = Phi(W_t; S_c, theta_1)`` on the disturbance
  graph. Every layer is ``H^l = sigma(A~(H^{l-1}) H^{l-1} W^l + H^{l-1} B^l)`` (eq. ``generic_gnn``)
  with no biases, no normalisation, no embeddings and no edge features, ``sigma = ReLU`` between
  layers and ``A~`` a row-wise softmax attention matrix, so that

      Phi(0) = 0 exactly,   ||Phi(W)||_F <= gamma(Phi) ||W||_F   for every graph,

  which is the hypothesis of Corollary 1. ``magnitude_gnn_gain_bound`` computes an upper bound on
  ``gamma(Phi)`` from the parameters (see its docstring for the derivation).

Graph form. Both networks run on the *dense* graph of one environment: node features
``(..., E, F)`` (leading axes, e.g. one per ego agent, are broadcast), a boolean adjacency
``adj (E, E)`` with ``adj[i, j]`` meaning "i receives from j", optional edge features
``(E, E, F_e)`` and a node mask ``(E,)``. Padded nodes neither send nor receive: messages are
masked by ``adj & mask_i & mask_j`` and the outputs of padded nodes are set to zero, so results on
active nodes equal those on the unpadded graph. Every layer also has a ``neighbours`` method, the
same maths on fixed-capacity neighbour lists (``GraphObs.neighbours``: ``E K`` messages), which
the policy runs where a system gives lists, and a ``segment`` method with ``jraph.segment_softmax``
/ ``jraph.segment_sum`` on an edge list. The segment path is the reference the tests compare the
dense and list paths against; all three share the parameters.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import jraph

# Attention logits are clipped to this range before the softmax. Within it the softmax is exact;
# the clip only protects against inf/NaN for adversarially large weights, and any clipped result is
# still a convex combination (so the magnitude gain bound is unaffected).
_LOGIT_CLIP = 1e6


# --------------------------------------------------------------------------------------------
# helpers


def masked_softmax(logits: jax.Array, mask: jax.Array, axis: int = -1) -> jax.Array:
    """Softmax over ``axis`` restricted to ``mask``; rows with no valid entry give all zeros.

    Masked entries get exactly zero weight, so the result is a convex combination over the valid
    entries (or zero). NaN/inf logits (overflow with adversarial weights) are sanitised first.
    """
    logits = jnp.clip(jnp.nan_to_num(logits, nan=0.0), -_LOGIT_CLIP, _LOGIT_CLIP)
    filled = jnp.where(mask, logits, -_LOGIT_CLIP)
    peak = jax.lax.stop_gradient(jnp.max(filled, axis=axis, keepdims=True))
    ex = jnp.where(mask, jnp.exp(filled - peak), 0.0)
    denom = jnp.sum(ex, axis=axis, keepdims=True)
    return ex / jnp.where(denom > 0, denom, 1.0)


def edge_mask(adj: jax.Array, node_mask: jax.Array, self_loops: bool = False) -> jax.Array:
    """``(E, E)`` receive mask: ``adj[i, j] & mask[i] & mask[j]`` (plus ``i == j`` for active i)."""
    m = adj.astype(bool) & node_mask[..., :, None] & node_mask[..., None, :]
    if self_loops:
        eye = jnp.eye(adj.shape[-1], dtype=bool)
        m = m | (eye & node_mask[..., :, None])
    return m


def masked_mean(h: jax.Array, node_mask: jax.Array) -> jax.Array:
    """Mean of ``h (..., E, F)`` over active nodes (critic readout); zeros if none is active."""
    m = node_mask.astype(h.dtype)[..., None]
    count = jnp.sum(m, axis=-2)
    return jnp.sum(h * m, axis=-2) / jnp.maximum(count, 1.0)


def gather_neighbours(h: jax.Array, index: jax.Array, axis: int = -2) -> jax.Array:
    """``h`` with its node axis ``axis`` (``(..., E, F)`` by default) at the neighbour lists ``index
    (E, K)`` -> ``(..., E, K, F)``; a padded entry (any index, masked by the caller) reads node 0."""
    return jnp.take(h, index, axis=axis, mode="clip")  # clipped, not filled: no select on the messages


def neighbour_receive_mask(valid: jax.Array, index: jax.Array, node_mask: jax.Array) -> jax.Array:
    """``(E, K)``: list entry (i, k) carries a message, its receiver i and sender ``index[i, k]`` both
    active (the neighbour-list form of ``edge_mask``)."""
    return valid & node_mask[..., :, None] & jnp.take(node_mask, index, axis=-1, mode="clip")


def with_self_loops(index: jax.Array, valid: jax.Array, node_mask: jax.Array):
    """The lists with every active node's own index appended: ``(E, K + 1)``."""
    e = index.shape[-2]
    own = jnp.broadcast_to(jnp.arange(e, dtype=index.dtype)[:, None], index.shape[:-1] + (1,))
    return jnp.concatenate([index, own], axis=-1), jnp.concatenate([valid, node_mask[..., :, None]], axis=-1)


class LayerNorm(nn.Module):
    """Layer normalisation over the last axis with learned ``scale`` and ``bias`` (as ``flax.linen.LayerNorm``).

    The same function and parameters as Flax's, written as a two-pass mean and variance, the form
    XLA:CPU runs faster over the message layer's ``(E, E, 16)`` messages (docs/performance.md,
    "Measured choices").
    """

    epsilon: float = 1e-6

    @nn.compact
    def __call__(self, x):
        f = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (f,))
        bias = self.param("bias", nn.initializers.zeros, (f,))
        c = x - jnp.mean(x, axis=-1, keepdims=True)
        var = jnp.mean(c * c, axis=-1, keepdims=True)
        return c * (jax.lax.rsqrt(var + self.epsilon) * scale) + bias


# --------------------------------------------------------------------------------------------
# InforMARL message layer


class EmbedMessageLayer(nn.Module):
    """First layer of the direction GNN (InforMARL's entity-embedding message layer).

    For every edge ``j -> i`` the message is ``MLP([x_j, emb(type_j), e_ij])`` and node ``i``
    receives the *sum* of its neighbours' messages. The MLP is ``Dense -> ReLU -> LayerNorm``
    followed by ``num_hidden_layers`` blocks of the same (hidden width ``hidden``). The first
    Dense acting on the concatenation is stored split into a node part (``node_in``, with the
    bias) and an edge part (``edge_kernel``); this is the same function, computed without an
    ``(E, E, F_in)`` concatenation.
    """

    hidden: int = 16
    num_hidden_layers: int = 1
    num_types: int = 3
    embed_dim: int = 2
    edge_dim: int = 1

    def setup(self):
        self.embed = nn.Embed(self.num_types, self.embed_dim)
        self.edge_kernel = self.param("edge_kernel", nn.initializers.lecun_normal(), (self.edge_dim, self.hidden))
        self.node_in = nn.Dense(self.hidden)
        self.norms = [LayerNorm() for _ in range(self.num_hidden_layers + 1)]
        self.hidden_layers = [nn.Dense(self.hidden) for _ in range(self.num_hidden_layers)]

    def _mlp_tail(self, pre):
        h = self.norms[0](nn.relu(pre))
        for dense, norm in zip(self.hidden_layers, self.norms[1:]):
            h = norm(nn.relu(dense(h)))
        return h

    def _node_part(self, x, entity_type):
        emb = self.embed(entity_type)
        emb = jnp.broadcast_to(emb, x.shape[:-1] + (self.embed_dim,))
        return self.node_in(jnp.concatenate([x, emb], axis=-1))

    def __call__(self, x, entity_type, edge_feats, recv_mask, offset=None):
        """Dense path. x (..., E, F), entity_type (E,), edge_feats (E, E, F_e), recv_mask (E, E).

        ``offset (E, F)``: if given, the message ``j -> i`` reads ``x_j - offset_i`` (the sender in
        the receiver's frame). ``node_in`` is affine, so ``node_in(x_j - offset_i) = node_in(x_j) -
        offset_i W_x``: an ``(E, H)`` correction, never an ``(E, E, F)`` tensor of relative features.
        """
        node = self._node_part(x, entity_type)  # (..., E_j, H)
        pre = node[..., None, :, :] + edge_feats @ self.edge_kernel  # (..., E_i, E_j, H)
        if offset is not None:
            w_x = self.node_in.variables["params"]["kernel"][: offset.shape[-1]]
            pre = pre - (offset @ w_x)[..., :, None, :]
        msg = self._mlp_tail(pre)
        return jnp.sum(jnp.where(recv_mask[..., None], msg, 0.0), axis=-2)

    def segment(self, x, entity_type, edge_feats, senders, receivers, offset=None):
        """Reference path on an edge list. x (n, F), entity_type (n,), edge_feats (n_e, F_e);
        ``offset (n, F)`` forms ``x_j - offset_i`` on every edge explicitly."""
        emb = self.embed(entity_type)[senders]
        xj = x[senders] if offset is None else x[senders] - offset[receivers]
        pre = self.node_in(jnp.concatenate([xj, emb], axis=-1)) + edge_feats @ self.edge_kernel
        return jraph.segment_sum(self._mlp_tail(pre), receivers, num_segments=x.shape[0])

    def neighbours(self, x, entity_type, nbr_edges, index, recv, offset=None):
        """Neighbour-list path: receiver i's K senders ``index (E, K)``, their edge features
        ``nbr_edges (E, K, F_e)`` and the mask ``recv (E, K)`` (``neighbour_receive_mask``); the
        dense path's maths on ``E K`` messages instead of ``E^2``."""
        node = gather_neighbours(self._node_part(x, entity_type), index)  # (..., E, K, H)
        pre = node + nbr_edges @ self.edge_kernel
        if offset is not None:
            w_x = self.node_in.variables["params"]["kernel"][: offset.shape[-1]]
            pre = pre - (offset @ w_x)[..., :, None, :]
        return jnp.sum(jnp.where(recv[..., None], self._mlp_tail(pre), 0.0), axis=-2)


# --------------------------------------------------------------------------------------------
# UniMP / TransformerConv attention layer


class GraphTransformerLayer(nn.Module):
    """UniMP / TransformerConv layer (Shi et al., 2020), heads averaged (paper eq. ``gnn_forward``).

        x_i' = W_root x_i + b_root + mean_h sum_j alpha^h_ij (W_v^h x_j + b_v^h + W_e^h e_ij)
        alpha^h_ij = softmax_{j in N(i)} ( (W_q^h x_i + b_q^h)^T (W_k^h x_j + b_k^h + W_e^h e_ij) / sqrt(C) )

    The edge projection ``W_e`` (no bias) is shared between keys and values, as in PyG. Because
    ``W_e e_ij`` is linear in the edge feature, the dense path never forms an ``(E, E, heads, C)``
    tensor: ``q_i . W_e e_ij = e_ij . (W_e^T q_i)`` and ``sum_j alpha_ij W_e e_ij =
    W_e (sum_j alpha_ij e_ij)``. A node with no neighbour aggregates zero (root term only).
    """

    features: int = 16
    heads: int = 3
    edge_dim: int = 1  # 0: no edge features
    root_weight: bool = True

    def setup(self):
        hc = self.heads * self.features
        self.query = nn.Dense(hc)
        self.key = nn.Dense(hc)
        self.value = nn.Dense(hc)
        if self.root_weight:
            self.root = nn.Dense(self.features)
        if self.edge_dim:
            self.edge_kernel = self.param("edge_kernel", nn.initializers.lecun_normal(), (self.edge_dim, hc))

    @property
    def use_edge(self) -> bool:
        return self.edge_dim > 0

    def _edge_kernel(self):
        """``W_e`` as ``(F_e, heads, C)``."""
        return self.edge_kernel.reshape(self.edge_dim, self.heads, self.features)

    def _qkv(self, x):
        split = lambda t: t.reshape(t.shape[:-1] + (self.heads, self.features))
        return split(self.query(x)), split(self.key(x)), split(self.value(x))

    def _finish(self, x, agg):
        out = jnp.mean(agg, axis=-2)
        if self.root_weight:
            out = out + self.root(x)
        return out

    def __call__(self, x, edge_feats, recv_mask):
        """Dense path. x (..., E, F), edge_feats (E, E, F_e) or None, recv_mask (E, E)."""
        q, k, v = self._qkv(x)  # (..., E, H, C)
        scale = 1.0 / math.sqrt(self.features)
        logits = jnp.einsum("...ihc,...jhc->...ijh", q, k)
        if self.use_edge:
            we = self._edge_kernel()  # (F_e, H, C)
            qe = jnp.einsum("...ihc,fhc->...ihf", q, we)
            logits = logits + jnp.einsum("ijf,...ihf->...ijh", edge_feats, qe)
        alpha = masked_softmax(logits * scale, recv_mask[..., None], axis=-2)  # over j
        agg = jnp.einsum("...ijh,...jhc->...ihc", alpha, v)
        if self.use_edge:
            ae = jnp.einsum("...ijh,ijf->...ihf", alpha, edge_feats)
            agg = agg + jnp.einsum("...ihf,fhc->...ihc", ae, we)
        return self._finish(x, agg)

    def segment(self, x, edge_feats, senders, receivers):
        """Reference path with ``jraph.segment_softmax`` over incoming edges."""
        n = x.shape[0]
        q, k, v = self._qkv(x)
        kj, vj = k[senders], v[senders]
        if self.use_edge:
            e = jnp.einsum("ef,fhc->ehc", edge_feats, self._edge_kernel())
            kj, vj = kj + e, vj + e
        logits = jnp.sum(q[receivers] * kj, axis=-1) / math.sqrt(self.features)  # (n_e, H)
        alpha = jraph.segment_softmax(logits, receivers, num_segments=n)
        agg = jraph.segment_sum(alpha[..., None] * vj, receivers, num_segments=n)
        return self._finish(x, agg)

    def neighbours(self, x, nbr_edges, index, recv, rows=None):
        """Neighbour-list path (see ``EmbedMessageLayer.neighbours``): the softmax over each
        receiver's K list entries. ``rows (R,)``: only these receivers' outputs ``(..., R, F)``, the
        others not computed (a readout's last layer).

        The keys and values are affine in the sender's input, so the layer reads the senders'
        inputs ``x_j`` (``(E, K, F)``), never per-head keys and values ``(E, K, heads, C)``:
        ``q_i . (W_k x_j + b_k) = (W_k^T q_i) . x_j + q_i . b_k`` and ``sum_j alpha_ij (W_v x_j +
        b_v + W_e e_ij) = W_v (sum_j alpha_ij x_j) + b_v sum_j alpha_ij + W_e (sum_j alpha_ij e_ij)``."""
        if self.is_initializing():  # the dense path's parameters, created by calling it
            self(x[..., :1, :], jnp.zeros((1, 1, self.edge_dim), x.dtype), jnp.ones((1, 1), bool))
        h, c = self.heads, self.features
        kernel = lambda d: d.variables["params"]["kernel"].reshape(-1, h, c)
        bias = lambda d: d.variables["params"]["bias"].reshape(h, c)
        if rows is not None:
            index, nbr_edges, recv = index[rows], nbr_edges[rows], recv[rows]
        xj = gather_neighbours(x, index)  # (..., R, K, F): every receiver's senders
        if rows is not None:
            x = jnp.take(x, rows, axis=-2)
        q = self.query(x).reshape(x.shape[:-1] + (h, c))  # (..., R, H, C)
        logits = jnp.einsum("...rhf,...rkf->...rkh", jnp.einsum("...rhc,fhc->...rhf", q, kernel(self.key)), xj)
        logits = logits + jnp.einsum("...rhc,hc->...rh", q, bias(self.key))[..., None, :]
        if self.use_edge:
            we = self._edge_kernel()  # (F_e, H, C)
            logits = logits + jnp.einsum("...rhg,rkg->...rkh", jnp.einsum("...rhc,ghc->...rhg", q, we), nbr_edges)
        alpha = masked_softmax(logits / math.sqrt(c), recv[..., None], axis=-2)  # over k: (..., R, K, H)
        agg = jnp.einsum("...rhf,fhc->...rhc", jnp.einsum("...rkh,...rkf->...rhf", alpha, xj), kernel(self.value))
        agg = agg + jnp.sum(alpha, axis=-2)[..., None] * bias(self.value)
        if self.use_edge:
            agg = agg + jnp.einsum("...rhg,ghc->...rhc", jnp.einsum("...rkh,rkg->...rhg", alpha, nbr_edges), we)
        return self._finish(x, agg)


# --------------------------------------------------------------------------------------------
# direction / critic GNN


class DirectionGNN(nn.Module):
    """The direction (and critic) GNN ``v_t = Phi(X_t; S_c, theta_2)`` of eq. ``direction_output``.

    ``EmbedMessageLayer`` followed by ``num_attention_layers`` ``GraphTransformerLayer`` with ReLU
    between layers. Returns node embeddings ``(..., E, hidden)`` (zero at padded nodes); use
    ``ego_readout`` (actors) or ``masked_mean`` (critic) for the readout.
    """

    hidden: int = 16
    heads: int = 3
    num_attention_layers: int = 2
    msg_hidden: int = 16
    msg_hidden_layers: int = 1
    num_types: int = 3
    embed_dim: int = 2
    edge_dim: int = 1

    def setup(self):
        self.message = EmbedMessageLayer(
            self.msg_hidden, self.msg_hidden_layers, self.num_types, self.embed_dim, self.edge_dim
        )
        self.attention = [
            GraphTransformerLayer(self.hidden, self.heads, self.edge_dim) for _ in range(self.num_attention_layers)
        ]

    def __call__(self, x, entity_type, edge_feats, adj, node_mask, offset=None):
        """Dense path. x (..., E, F), entity_type (E,), edge_feats (E, E) or (E, E, F_e), adj (E, E);
        ``offset (E, F)``: first-layer messages read ``x_j - offset_i`` (see ``EmbedMessageLayer``)."""
        if edge_feats.ndim == adj.ndim:
            edge_feats = edge_feats[..., None]
        recv = edge_mask(adj, node_mask)
        alive = node_mask[..., None].astype(x.dtype)
        h = self.message(x, entity_type, edge_feats, recv, offset) * alive
        for i, layer in enumerate(self.attention):
            if i > 0:
                h = nn.relu(h)
            h = layer(h, edge_feats, recv) * alive
        return h

    def segment(self, x, entity_type, edge_feats, senders, receivers, offset=None):
        """Reference path on the unpadded graph given as an edge list (edge_feats (n_e, F_e))."""
        if edge_feats.ndim == 1:
            edge_feats = edge_feats[:, None]
        h = self.message.segment(x, entity_type, edge_feats, senders, receivers, offset)
        for i, layer in enumerate(self.attention):
            if i > 0:
                h = nn.relu(h)
            h = layer.segment(h, edge_feats, senders, receivers)
        return h

    def neighbours(self, x, entity_type, nbr_edges, index, valid, node_mask, offset=None, rows=None):
        """Neighbour-list path: ``index``/``valid (E, K)`` receiver i's senders, ``nbr_edges (E, K,
        F_e)``. ``rows (R,)``: the embeddings of these nodes only, ``(R, hidden)``, the last layer
        computed for them alone (the actor reads its agents' nodes)."""
        if nbr_edges.ndim == index.ndim:
            nbr_edges = nbr_edges[..., None]
        recv = neighbour_receive_mask(valid, index, node_mask)
        alive = node_mask[..., None].astype(x.dtype)
        h = self.message.neighbours(x, entity_type, nbr_edges, index, recv, offset) * alive
        for i, layer in enumerate(self.attention):
            if i > 0:
                h = nn.relu(h)
            last = i == len(self.attention) - 1 and rows is not None
            h = layer.neighbours(h, nbr_edges, index, recv, rows if last else None)
            h = h * (jnp.take(alive, rows, axis=-2) if last else alive)
        return jnp.take(h, rows, axis=-2) if rows is not None and not self.attention else h


def ego_readout(h: jax.Array, agent_node: jax.Array) -> jax.Array:
    """Actor readout: ``h (A, E, F)`` computed on agent a's ego graph -> row ``h[a, agent_node[a]]`` (A, F)."""
    return h[..., jnp.arange(h.shape[-3]), agent_node, :]


# --------------------------------------------------------------------------------------------
# zero-preserving magnitude GNN


class ZeroPreservingAttention(nn.Module):
    """One magnitude-GNN layer ``A~(H) H W + H B`` (eq. ``generic_gnn`` without the nonlinearity).

    ``A~`` is the row-stochastic softmax attention ``softmax_j(q_i^T k_j / sqrt(C))`` with
    ``q = H W_q``, ``k = H W_k``; ``heads`` heads are averaged: ``mean_h A~_h H W_h``. No biases
    anywhere, so the layer maps 0 to 0 exactly (at ``H = 0`` the attention is uniform and multiplies
    zero). ``B`` is the root (skip) weight.

    ``degree_normalized``: node j's value is divided by ``sqrt(c_j)``, ``c_j`` the number of nodes
    that receive from it, ``mean_h A~_h D^{-1/2} H W_h + H B``: each node needs only its own degree,
    and the layer's gain is then ``mean_h ||W_h|| + ||B||`` on every graph
    (``magnitude_gnn_gain_bound``).
    """

    features: int = 16
    heads: int = 1
    root_weight: bool = True
    degree_normalized: bool = False

    def setup(self):
        hc = self.heads * self.features
        self.query = nn.Dense(hc, use_bias=False)
        self.key = nn.Dense(hc, use_bias=False)
        self.value = nn.Dense(hc, use_bias=False)
        if self.root_weight:
            self.root = nn.Dense(self.features, use_bias=False)

    def _qkv(self, x):
        split = lambda t: t.reshape(t.shape[:-1] + (self.heads, self.features))
        return split(self.query(x)), split(self.key(x)), split(self.value(x))

    def _finish(self, x, agg):
        out = jnp.mean(agg, axis=-2)
        return out + self.root(x) if self.root_weight else out

    def __call__(self, x, recv_mask):
        q, k, v = self._qkv(x)
        if self.degree_normalized:
            receivers = jnp.sum(recv_mask, axis=-2).astype(x.dtype)  # (E,): c_j
            v = v * jax.lax.rsqrt(jnp.maximum(receivers, 1.0))[..., :, None, None]
        logits = jnp.einsum("...ihc,...jhc->...ijh", q, k) / math.sqrt(self.features)
        alpha = masked_softmax(logits, recv_mask[..., None], axis=-2)
        return self._finish(x, jnp.einsum("...ijh,...jhc->...ihc", alpha, v))

    def segment(self, x, senders, receivers):
        n = x.shape[0]
        q, k, v = self._qkv(x)
        if self.degree_normalized:
            count = jraph.segment_sum(jnp.ones(senders.shape, x.dtype), senders, num_segments=n)
            v = v * jax.lax.rsqrt(jnp.maximum(count, 1.0))[:, None, None]
        logits = jnp.sum(q[receivers] * k[senders], axis=-1) / math.sqrt(self.features)
        alpha = jraph.segment_softmax(logits, receivers, num_segments=n)
        return self._finish(x, jraph.segment_sum(alpha[..., None] * v[senders], receivers, num_segments=n))

    def neighbours(self, x, index, recv, rows=None):
        """Neighbour-list path: receiver i attends over its list ``index (E, K)`` where ``recv``;
        ``rows (R,)``: only these receivers' outputs (see ``GraphTransformerLayer.neighbours``)."""
        q, k, v = self._qkv(x)
        if self.degree_normalized:
            e = x.shape[-2]
            receivers = jax.ops.segment_sum(recv.reshape(-1).astype(x.dtype), jnp.maximum(index, 0).reshape(-1), e)
            v = v * jax.lax.rsqrt(jnp.maximum(receivers, 1.0))[..., :, None, None]
        if rows is not None:
            x, q, index, recv = jnp.take(x, rows, axis=-2), jnp.take(q, rows, axis=-3), index[rows], recv[rows]
        kj, vj = gather_neighbours(k, index, -3), gather_neighbours(v, index, -3)
        logits = jnp.einsum("...ihc,...ikhc->...ikh", q, kj) / math.sqrt(self.features)
        alpha = masked_softmax(logits, recv[..., None], axis=-2)
        return self._finish(x, jnp.einsum("...ikh,...ikhc->...ihc", alpha, vj))


class MagnitudeGNN(nn.Module):
    """Zero-preserving, finite-gain GNN ``z_t = Phi(W_t; S_c, theta_1)`` on the disturbance graph.

    ``features`` lists the width of every layer (the last is the output size of ``z``); ReLU
    between layers, none after the last. ``self_loops`` adds ``i -> i`` to the attention so an
    isolated node still attends to itself (the root weight ``B`` also passes its own input).
    ``degree_normalized``: see ``ZeroPreservingAttention``.
    """

    features: Sequence[int] = (16, 16)
    heads: int = 1
    self_loops: bool = True
    root_weight: bool = True
    degree_normalized: bool = False

    def setup(self):
        self.layers = [
            ZeroPreservingAttention(f, self.heads, self.root_weight, self.degree_normalized) for f in self.features
        ]

    def __call__(self, w, adj, node_mask):
        """Dense path. w (..., E, F_in), adj (E, E), node_mask (E,) -> z (..., E, features[-1])."""
        recv = edge_mask(adj, node_mask, self.self_loops)
        alive = node_mask[..., None].astype(w.dtype)
        h = w * alive
        for i, layer in enumerate(self.layers):
            if i > 0:
                h = nn.relu(h)
            h = layer(h, recv) * alive
        return h

    def segment(self, w, senders, receivers):
        """Reference path (self loops, if any, must be in the edge list)."""
        h = w
        for i, layer in enumerate(self.layers):
            if i > 0:
                h = nn.relu(h)
            h = layer.segment(h, senders, receivers)
        return h

    def neighbours(self, w, index, valid, node_mask, rows=None):
        """Neighbour-list path: ``index``/``valid (E, K)`` receiver i's senders (self loops added
        here); ``rows (R,)``: these nodes' outputs only, the last layer computed for them alone."""
        if self.self_loops:
            index, valid = with_self_loops(index, valid, node_mask)
        recv = neighbour_receive_mask(valid, index, node_mask)
        alive = node_mask[..., None].astype(w.dtype)
        h = w * alive
        for i, layer in enumerate(self.layers):
            if i > 0:
                h = nn.relu(h)
            last = i == len(self.layers) - 1 and rows is not None
            h = layer.neighbours(h, index, recv, rows if last else None)
            h = h * (jnp.take(alive, rows, axis=-2) if last else alive)
        return jnp.take(h, rows, axis=-2) if rows is not None and not self.layers else h


def spectral_norm(w: jax.Array) -> jax.Array:
    """Largest singular value of a matrix (the l2 operator norm)."""
    return jnp.linalg.norm(w, ord=2)


def magnitude_gnn_gain_bound(
    params, max_degree, self_loops: bool = True, heads: int = 1, degree_normalized: bool = False
) -> jax.Array:
    """Upper bound on the gain ``gamma(Phi)`` of ``MagnitudeGNN``: ``||Phi(W)||_F <= gamma ||W||_F``.

    Derivation (per time step; ``Phi`` is memoryless, so the same bound holds for the l2 norm over
    time used in Corollary 1). For a row-stochastic (or zero-row) ``A~`` with at most ``c`` nonzero
    entries in every column, Jensen gives ``||A~ X||_F^2 <= sum_i sum_j a_ij ||x_j||^2
    <= (max_j sum_i a_ij) ||X||_F^2 <= c ||X||_F^2``; ``c = max_degree + 1`` with self loops
    (``max_degree`` without). With ``|ReLU(x)| <= |x|`` every layer satisfies
    ``||mean_h A~_h H W_h + H B|| <= (sqrt(c) mean_h ||W_h||_2 + ||B||_2) ||H||``, and
    ``gamma(Phi) <= prod_layers (sqrt(c) mean_h ||W_h||_2 + ||B||_2)``. The bound holds for every
    graph whose maximum degree is at most ``max_degree`` (``max_degree = E - 1`` covers all graphs
    on E nodes), whatever the attention scores.

    ``degree_normalized`` (values divided by ``sqrt(c_j)``, ``c_j`` the receivers of node j):
    ``||A~ D^{-1/2} X||_F^2 <= sum_j (sum_i a_ij / c_j) ||x_j||^2 <= ||X||_F^2``, since ``a_ij <= 1``
    is nonzero for at most ``c_j`` receivers ``i``; the factor ``sqrt(c)`` becomes 1 and the bound
    holds for every graph (``max_degree`` is unused).

    Args:
      params: the ``MagnitudeGNN`` parameters (the dict holding ``layers_0``, ``layers_1``, ...).
    """
    if degree_normalized:
        root_c = jnp.ones((), jnp.float32)
    else:
        root_c = jnp.sqrt(jnp.maximum(jnp.asarray(max_degree, jnp.float32) + (1.0 if self_loops else 0.0), 0.0))
    gamma = jnp.asarray(1.0, jnp.float32)
    i = 0
    while f"layers_{i}" in params:
        layer = params[f"layers_{i}"]
        wv = layer["value"]["kernel"]
        f_in, hc = wv.shape
        c_out = hc // heads
        wv = wv.reshape(f_in, heads, c_out)
        agg = jnp.mean(jnp.stack([spectral_norm(wv[:, h, :]) for h in range(heads)]))
        root = spectral_norm(layer["root"]["kernel"]) if "root" in layer else 0.0
        gamma = gamma * (root_c * agg + root)
        i += 1
    return gamma


def _layer_norms(layer, heads: int):
    """``(||W_h||_2 for every head, ||B||_2)`` of one ``ZeroPreservingAttention`` layer."""
    wv = layer["value"]["kernel"]
    f_in, hc = wv.shape
    wv = wv.reshape(f_in, heads, hc // heads)
    w = jnp.stack([spectral_norm(wv[:, h, :]) for h in range(heads)])
    b = spectral_norm(layer["root"]["kernel"]) if "root" in layer else jnp.zeros(())
    return w, b


def magnitude_gnn_perturbation_terms(
    params, params_hat, max_degree, max_degree_hat=None, self_loops: bool = True, heads: int = 1
) -> dict:
    """Lemma 1's constants for two ``MagnitudeGNN``s ``Phi`` (``params``) and ``Phi_hat`` (``params_hat``).

    Paper, Lemma 1: ``||Phi(X) - Phi_hat(X)|| <= L_sigma^L ||X|| sum_i Delta_i prod_{j>i} rho_j
    prod_{v<i} zeta_v`` with ``rho_j = ||S|| ||W^j|| + ||B^j||``, ``zeta_v = ||S_hat|| ||W_hat^v|| +
    ||B_hat^v||`` and ``Delta_i = ||dS|| ||dW^i|| + ||dS|| ||W^i|| + ||dB^i|| + ||S|| ||dW^i||``.
    Here the bound is the l2 case: ``||.||`` is the Frobenius norm on node features and the spectral
    norm on matrices. The paper's proof needs only submultiplicativity, and
    ``||S H W||_F <= ||S||_2 ||H||_F ||W||_2`` supplies it at every step (the paper states the lemma
    with element-wise p-norms); ``L_sigma = 1`` (ReLU between layers, none after the last); with several heads
    every ``||W||`` term is the mean over heads (the layer averages them).

    The support ``S`` is the attention matrix, which depends on the layer's input and on the graph,
    so it cannot be held fixed: it is bounded for every graph of maximum degree ``max_degree``
    (``||S||_2 <= sqrt(c)``, ``c = max_degree + 1`` with self loops, see ``magnitude_gnn_gain_bound``),
    ``S_hat`` likewise with ``max_degree_hat`` (default the same), and ``||dS||_2 <= ||S||_2 +
    ||S_hat||_2``. The bound therefore covers any change of topology between the two runs.

    Returns ``{"rho", "zeta", "delta"}`` (one entry per layer), ``"lemma"`` (the sum above, the
    factor of ``||X||``) and ``"gain_hat" = prod_v zeta_v`` (``gamma(Phi_hat)``, Corollary 1).
    """
    loops = 1.0 if self_loops else 0.0
    s = jnp.sqrt(jnp.maximum(jnp.asarray(max_degree, jnp.float32) + loops, 0.0))
    s_hat = (
        s if max_degree_hat is None else jnp.sqrt(jnp.maximum(jnp.asarray(max_degree_hat, jnp.float32) + loops, 0.0))
    )
    d_s = s + s_hat
    rho, zeta, delta = [], [], []
    i = 0
    while f"layers_{i}" in params:
        layer, layer_hat = params[f"layers_{i}"], params_hat[f"layers_{i}"]
        w, b = _layer_norms(layer, heads)
        w_hat, b_hat = _layer_norms(layer_hat, heads)
        diff = jax.tree_util.tree_map(lambda x, y: y - x, layer, layer_hat)
        d_w, d_b = _layer_norms(diff, heads)
        rho.append(s * jnp.mean(w) + b)
        zeta.append(s_hat * jnp.mean(w_hat) + b_hat)
        delta.append(jnp.mean(d_s * d_w + d_s * w + s * d_w) + d_b)
        i += 1
    lemma = sum(delta[i] * math.prod(rho[i + 1 :]) * math.prod(zeta[:i]) for i in range(len(delta)))
    return {
        "rho": jnp.stack(rho),
        "zeta": jnp.stack(zeta),
        "delta": jnp.stack(delta),
        "lemma": lemma,
        "gain_hat": math.prod(zeta),
    }
