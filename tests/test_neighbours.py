"""The cell-list neighbour search (``envs.neighbours``) against brute force: the same neighbours,
nearest first, wherever the capacities hold them, and every overflow counted."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.neighbours import NO_NEIGHBOUR, radius_neighbours

WORLD = 8.0


def brute_force(pos, mask, radius):
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    near = (d < radius) & mask[:, None] & mask[None, :] & ~np.eye(len(pos), dtype=bool)
    return near, d


@functools.lru_cache(maxsize=None)
def search(capacity, run_capacity):
    return jax.jit(
        functools.partial(
            radius_neighbours, world_size=WORLD, cell_size=1.0, capacity=capacity, run_capacity=run_capacity
        )
    )


@settings(max_examples=12, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 200),
    clustered=st.booleans(),
    radius=st.sampled_from([0.3, 0.7, 1.0]),
)
def test_neighbours_agree_with_brute_force(seed, n, clustered, radius):
    rng = np.random.default_rng(seed)
    spread = 1.0 if clustered else WORLD / 2
    pos = np.clip(rng.normal(0, spread, (200, 2)) if clustered else rng.uniform(-spread, spread, (200, 2)), -4, 4)
    pos = pos.astype(np.float32)
    mask = np.arange(200) < n
    out = jax.device_get(search(16, 32)(jnp.asarray(pos), jnp.asarray(mask), radius))
    near, d = brute_force(pos, mask, radius)
    for i in range(200):
        got = out.index[i][out.valid[i]]
        truth = np.flatnonzero(near[i])
        dropped = out.overflow[i] + out.cell_overflow[i]
        assert (out.index[i][~out.valid[i]] == NO_NEIGHBOUR).all()
        assert np.all(np.diff(d[i, got]) >= -1e-6)  # nearest first
        np.testing.assert_allclose(out.distance[i][out.valid[i]], d[i, got], atol=1e-5)
        assert (out.distance[i][~out.valid[i]] == 0).all()
        assert set(got) <= set(truth)
        if out.cell_overflow[i] == 0:
            # every neighbour was read: the list holds the nearest min(K, count) and counts the rest
            assert len(got) == min(16, len(truth)) and out.overflow[i] == max(0, len(truth) - 16)
            assert np.allclose(np.sort(d[i, got]), np.sort(d[i, truth])[: len(got)], atol=1e-6)
        else:
            assert dropped > 0
        if not mask[i]:
            assert len(got) == 0 and dropped == 0


def test_overflow_is_counted_not_silent():
    """Thirty points in one cell: a list of 4 keeps the 4 nearest and counts 25 more; a read of 8 per
    row of cells counts the candidates it left unread."""
    rng = np.random.default_rng(0)
    pos = jnp.asarray(rng.uniform(0.1, 0.4, (30, 2)), jnp.float32)
    mask = jnp.ones(30, bool)
    out = search(4, 64)(pos, mask, 1.0)
    assert (np.asarray(out.valid).sum(1) == 4).all() and (np.asarray(out.overflow) == 25).all()
    assert (np.asarray(out.cell_overflow) == 0).all()
    out = search(4, 8)(pos, mask, 1.0)
    assert (np.asarray(out.cell_overflow) == 22).all()


def test_a_radius_beyond_the_cells_is_refused():
    with pytest.raises(ValueError, match="cell_size"):
        radius_neighbours(
            jnp.zeros((3, 2)), jnp.ones(3, bool), 1.5, world_size=WORLD, cell_size=1.0, capacity=2, run_capacity=4
        )


def test_every_command_reports_the_overflow():
    """``mad_gnn.evaluate`` reports ``graph_overflow`` for a system that gives neighbour lists, the
    largest count of any step's: positive with lists too short for the graph, zero with long ones, and
    absent for a dense observation."""
    from mad_gnn.config import TrainConfig
    from mad_gnn.evaluate import actor_config, evaluate
    from mad_gnn.policy import make_policy

    def overflow(capacity):
        config = TrainConfig().replace(**{"env.neighbour_capacity": capacity, "env.episode_length": 5})
        spec = config.network_system.spec(config.env)
        params = make_policy(actor_config(config), spec).init(jax.random.PRNGKey(0))
        return evaluate(config, params, [5], episodes=2, seed=0)[5].get("graph_overflow")

    assert overflow(0) is None
    assert overflow(2) > 0
    assert overflow(12) == 0
