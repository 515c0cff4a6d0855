"""Fixed-capacity neighbour lists without N^2 work: a cell list on a square world.

A swarm at constant density has a bounded number of neighbours within a communication radius, so
each agent's graph work should be proportional to them. ``radius_neighbours`` finds, for every
point, up to ``capacity`` other active points within ``radius``, in ``O(N log N + cells + N * 3 *
run_capacity)``: the points are sorted by the cell (of side ``radius``) they fall in, row by row,
so the three cells of one row of a point's 3 x 3 block are one contiguous run of that order; each
run's place is found by counting, and each point reads its three runs, at most ``run_capacity``
points from each. Every shape is static (jit, vmap), set by the capacities and the number of cells
per side.

Nothing is dropped in silence. ``NeighbourList.overflow`` counts, per point, the neighbours within
the radius that the list could not hold (more than ``capacity`` of them: the farthest are left
out); ``NeighbourList.cell_overflow`` counts, per point, the candidates left unread because a run
held more than ``run_capacity`` points (an upper bound on the neighbours missed that way). Both are
zero when the list is exact; a caller reports them as metrics.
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
    unread because a row of cells was over its capacity."""

    index: jax.Array
    valid: jax.Array
    distance: jax.Array
    overflow: jax.Array
    cell_overflow: jax.Array


@struct.dataclass
class Candidates:
    """What a cell list reads for every query point: ``index (N, 3 R)`` the points of the 3 x 3 cells
    around it, row by row (at most ``run_capacity`` R of each row's three cells; a valid entry where
    ``read``, the query itself excluded) and ``cell_overflow (N,)`` the points those rows held
    beyond R, left unread."""

    index: jax.Array
    read: jax.Array
    cell_overflow: jax.Array


def cell_candidates(
    pos: jax.Array, mask: jax.Array, *, world_size: float, cell_size: float, run_capacity: int, queries=None
) -> Candidates:
    """Every active point's candidates in the 3 x 3 cells around it (``Candidates``).

    The world ``[-world_size/2, world_size/2]^2`` is cut into ``floor(world_size / cell_size)`` cells
    per side, each at least ``cell_size`` wide, so every point closer than ``cell_size`` lies in one
    of the 9 cells around; points outside the world are clipped into its border cells. The points
    are sorted by cell id ``row * side + column``, so a row's three cells ``(r, c - 1 .. c + 1)`` are
    one run of that order, found by counting (``O(N + cells)``). ``mask``: inactive points are
    nobody's candidates and have none. ``queries`` (static): only the first ``queries`` points ask
    (``N`` rows by default).
    """
    n = pos.shape[0]
    side = max(1, int(world_size // cell_size))
    cell = world_size / side
    ij = jnp.clip(jnp.floor((pos + 0.5 * world_size) / cell).astype(jnp.int32), 0, side - 1)  # (N, 2)
    empty = side * side  # the inactive points' cell, never read
    ids = jnp.where(mask, ij[:, 0] * side + ij[:, 1], empty)
    order = jnp.argsort(ids)
    # where each cell's run starts in the sorted order, by counting (the cells grow with the world)
    count = jnp.zeros((empty + 1,), jnp.int32).at[ids].add(1)
    start = jnp.cumsum(count) - count  # (cells + 1,); start[empty] is past every active point

    q = n if queries is None else int(queries)
    row = ij[:q, 0:1] + jnp.arange(-1, 2, dtype=jnp.int32)[None]  # (Q, 3) the block's rows
    inside = (row >= 0) & (row < side) & mask[:q, None]
    first = row * side + jnp.maximum(ij[:q, 1:2] - 1, 0)  # the run's first and last cells
    last = row * side + jnp.minimum(ij[:q, 1:2] + 1, side - 1)
    r_start = start[jnp.where(inside, first, empty)]
    r_count = jnp.where(
        inside, start[jnp.where(inside, last, empty)] + count[jnp.where(inside, last, empty)] - r_start, 0
    )
    slot = jnp.arange(run_capacity, dtype=jnp.int32)
    read = slot[None, None, :] < r_count[..., None]  # (Q, 3, R)
    index = order[jnp.clip(r_start[..., None] + slot, 0, n - 1)].reshape(q, -1)  # (Q, 3 R)
    read = read.reshape(q, -1) & (index != jnp.arange(q)[:, None])
    cell_overflow = jnp.sum(jnp.maximum(r_count - run_capacity, 0), axis=-1)
    return Candidates(index=index.astype(jnp.int32), read=read, cell_overflow=cell_overflow.astype(jnp.int32))


def radius_neighbours(
    pos: jax.Array,
    mask: jax.Array,
    radius,
    *,
    world_size: float,
    cell_size: float,
    capacity: int,
    run_capacity: int,
) -> NeighbourList:
    """Up to ``capacity`` active points closer than ``radius`` to each point (itself excluded), nearest first.

    Args:
      pos: ``(N, 2)`` positions in ``[-world_size/2, world_size/2]^2``; points outside are clipped
        into the border cells (still found, by their true distance).
      mask: ``(N,)`` bool, active points; inactive ones neither have nor are neighbours.
      radius: the communication radius (may be traced), at most ``cell_size``.
      world_size, cell_size, run_capacity: static, the cells of ``cell_candidates``.
      capacity: K, the neighbour list's width.
    """
    if not isinstance(radius, jax.core.Tracer) and float(radius) > cell_size:
        raise ValueError(f"radius {float(radius)} exceeds cell_size {cell_size}: neighbours could be missed")
    c = cell_candidates(pos, mask, world_size=world_size, cell_size=cell_size, run_capacity=run_capacity)
    cand = c.index
    # by components, which XLA:CPU runs faster than a reduction over a size-2 minor axis
    dx = pos[:, 0][cand] - pos[:, 0][:, None]
    dy = pos[:, 1][cand] - pos[:, 1][:, None]
    d2 = dx * dx + dy * dy
    near = c.read & (d2 < jnp.asarray(radius, pos.dtype) ** 2)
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
        cell_overflow=c.cell_overflow,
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
