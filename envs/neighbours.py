"""Fixed-capacity neighbour lists without N^2 work: a cell list on a square world.

A swarm at constant density has a bounded number of neighbours within a communication radius, so
each agent's graph work should be proportional to them. ``radius_neighbours`` finds, for every
point, up to ``capacity`` other active points within ``radius``, in ``O(N log N + N * 9 *
cell_capacity)``: the points are sorted by the cell (of side ``radius``) they fall in, each cell's
run in the sorted order is found by binary search, and each point reads the runs of its own and
the 8 surrounding cells, at most ``cell_capacity`` points from each. Every shape is static (jit,
vmap), set by the capacities and the number of cells per side.

Nothing is dropped in silence. ``NeighbourList.overflow`` counts, per point, the neighbours within
the radius that the list could not hold (more than ``capacity`` of them: the farthest are left
out); ``NeighbourList.cell_overflow`` counts, per point, the candidates left unread in its 9 cells
because a cell held more than ``cell_capacity`` points (an upper bound on the neighbours missed
that way). Both are zero when the list is exact; a caller reports them as metrics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.system import Neighbours

NO_NEIGHBOUR = -1


@struct.dataclass
class NeighbourList:
    """``index (N, K)`` int32 neighbour indices (``NO_NEIGHBOUR`` where ``valid`` is false), nearest
    first; ``valid (N, K)`` bool; ``distance (N, K)`` to each (0 where not valid); ``overflow (N,)``
    int32 neighbours within the radius beyond the K kept; ``cell_overflow (N,)`` int32 candidates
    unread because a cell was over its capacity."""

    index: jax.Array
    valid: jax.Array
    distance: jax.Array
    overflow: jax.Array
    cell_overflow: jax.Array


def radius_neighbours(
    pos: jax.Array,
    mask: jax.Array,
    radius,
    *,
    world_size: float,
    cell_size: float,
    capacity: int,
    cell_capacity: int,
) -> NeighbourList:
    """Up to ``capacity`` active points closer than ``radius`` to each point (itself excluded), nearest first.

    Args:
      pos: ``(N, 2)`` positions in ``[-world_size/2, world_size/2]^2``; points outside are clipped
        into the border cells (still found, by their true distance).
      mask: ``(N,)`` bool, active points; inactive ones neither have nor are neighbours.
      radius: the communication radius (may be traced), at most ``cell_size``.
      world_size, cell_size: static; the world is cut into ``floor(world_size / cell_size)`` cells per
        side, each at least ``cell_size`` wide, so every neighbour lies in one of the 9 cells around.
      capacity: K, the neighbour list's width; ``cell_capacity``: the points read per cell.
    """
    n = pos.shape[0]
    side = max(1, int(world_size // cell_size))
    cell = world_size / side
    if not isinstance(radius, jax.core.Tracer) and float(radius) > cell_size:
        raise ValueError(f"radius {float(radius)} exceeds cell_size {cell_size}: neighbours could be missed")
    ij = jnp.clip(jnp.floor((pos + 0.5 * world_size) / cell).astype(jnp.int32), 0, side - 1)  # (N, 2)
    empty = side * side  # the inactive points' cell, never read
    ids = jnp.where(mask, ij[:, 0] * side + ij[:, 1], empty)
    order = jnp.argsort(ids)
    sorted_ids = ids[order]
    cells = jnp.arange(empty + 1, dtype=ids.dtype)
    start = jnp.searchsorted(sorted_ids, cells, side="left")
    count = jnp.searchsorted(sorted_ids, cells, side="right") - start  # (cells + 1,)

    offsets = jnp.asarray([(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)], jnp.int32)  # (9, 2)
    nij = ij[:, None, :] + offsets[None]  # (N, 9, 2)
    inside = jnp.all((nij >= 0) & (nij < side), axis=-1)
    nid = jnp.where(inside, nij[..., 0] * side + nij[..., 1], empty)
    c_start, c_count = start[nid], jnp.where(inside, count[nid], 0)  # (N, 9)
    slot = jnp.arange(cell_capacity, dtype=jnp.int32)
    read = slot[None, None, :] < c_count[..., None]  # (N, 9, C)
    cand = order[jnp.clip(c_start[..., None] + slot, 0, n - 1)]  # (N, 9, C)
    cell_overflow = jnp.sum(jnp.maximum(c_count - cell_capacity, 0), axis=-1)

    cand = cand.reshape(n, -1)
    read = read.reshape(n, -1) & (cand != jnp.arange(n)[:, None])
    d2 = jnp.sum((pos[cand] - pos[:, None, :]) ** 2, axis=-1)
    near = read & (d2 < jnp.asarray(radius, pos.dtype) ** 2) & mask[:, None]
    found = jnp.sum(near, axis=-1)
    k = min(capacity, cand.shape[1])
    score, pick = jax.lax.top_k(jnp.where(near, -d2, -jnp.inf), k)
    valid = jnp.isfinite(score)
    index = jnp.where(valid, jnp.take_along_axis(cand, pick, axis=-1), NO_NEIGHBOUR)
    distance = jnp.where(valid, jnp.sqrt(jnp.maximum(-score, 0.0)), 0.0)
    if k < capacity:  # a list wider than the candidates: padded
        index = jnp.pad(index, ((0, 0), (0, capacity - k)), constant_values=NO_NEIGHBOUR)
        valid = jnp.pad(valid, ((0, 0), (0, capacity - k)))
        distance = jnp.pad(distance, ((0, 0), (0, capacity - k)))
    return NeighbourList(
        index=index.astype(jnp.int32),
        valid=valid,
        distance=distance,
        overflow=jnp.where(mask, jnp.maximum(found - capacity, 0), 0).astype(jnp.int32),
        cell_overflow=jnp.where(mask, cell_overflow, 0).astype(jnp.int32),
    )


def from_adjacency(adj: jax.Array, edges: jax.Array, capacity: int) -> Neighbours:
    """``GraphObs.neighbours`` of a dense graph ``adj (E, E)``, ``edges (E, E, F_e)``: each row's first
    ``capacity`` senders in index order (``O(E^2)``: for systems whose graph is dense already, and for
    tests), the rest counted in ``overflow``."""
    e = adj.shape[-1]
    k = min(capacity, e)
    score = jnp.where(adj, -jnp.arange(e, dtype=jnp.float32), -jnp.inf)
    top, index = jax.lax.top_k(score, k)
    valid = jnp.isfinite(top)
    nbr_edges = jnp.take_along_axis(edges, index[..., None], axis=-2)
    if k < capacity:
        pad = capacity - k
        index = jnp.pad(index, ((0, 0), (0, pad)))
        valid = jnp.pad(valid, ((0, 0), (0, pad)))
        nbr_edges = jnp.pad(nbr_edges, ((0, 0), (0, pad), (0, 0)))
    degree = jnp.sum(adj, axis=-1)
    return Neighbours(
        index=jnp.where(valid, index, NO_NEIGHBOUR).astype(jnp.int32),
        valid=valid,
        edges=jnp.where(valid[..., None], nbr_edges, 0.0),
        overflow=jnp.maximum(degree - capacity, 0).astype(jnp.int32),
    )
