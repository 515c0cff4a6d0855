"""Navigation at constant density (``envs.navigation.constant_density``): the world grows with
sqrt(N) and the obstacles with N, and each agent keeps the N = 5 task's trip (its goal drawn around
its start), so that transfer to large teams is measured in the regime a swarm lives in."""

import jax
import numpy as np
import pytest

from envs import navigation as nav

BASE = nav.EnvParams()


def trips(params, n, episodes=64):
    keys = jax.random.split(jax.random.PRNGKey(0), episodes)
    _, s = jax.jit(jax.vmap(lambda k: nav.reset(k, params, n)))(keys)
    return np.asarray(s.goal_pos - s.agent_pos), np.asarray(s.goal_pos), np.asarray(s.agent_pos)


def test_sizes_grow_with_the_team():
    p = nav.constant_density(BASE, 80)
    assert p.max_agents == 80 and p.num_obstacles == 48
    assert p.world_size == pytest.approx(4.0) and p.comm_radius == BASE.comm_radius
    with pytest.raises(ValueError, match="num_agents"):
        nav.constant_density(BASE, 0)


def test_each_agent_keeps_the_small_tasks_trip():
    """The mean start-to-goal distance at N = 80 is the paper's N = 5 one within 10%, every goal lies
    in the box of ``goal_spread`` around its start and in the world's inner part."""
    base_trip = np.linalg.norm(trips(BASE, 5)[0], axis=-1).mean()
    p = nav.constant_density(BASE, 80)
    offset, goal, _ = trips(p, 80, episodes=16)
    assert np.linalg.norm(offset, axis=-1).mean() == pytest.approx(base_trip, rel=0.1)
    assert np.abs(offset).max() <= p.goal_spread + 1e-5
    assert np.abs(goal).max() <= p.world_size * p.spawn_fraction + 1e-5
