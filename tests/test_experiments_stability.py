"""The stability figure's computation (paper Fig. 1, ``experiments/paper/fig_stability.py``) and the GIFs.

Untrained policies on a scenario padded to 10 agents, stochastic actions, disturbance on.
"""

import os

import jax
import numpy as np
import pytest
from PIL import Image

from envs.navigation import EnvParams
from experiments.paper.fig_stability import stability_curves, stability_norms, summary, untrained
from mad_gnn.cli.gif import episode_states, write_episode_gif

ENV10 = EnvParams(max_agents=10)
NS = (1, 5, 10)
STEPS, EPISODES = 60, 3
KEY = jax.random.PRNGKey(3)


@pytest.fixture(scope="module")
def mad():
    return untrained("mad_gnn", ENV10, jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def mad_norms(mad):
    policy, params = mad
    return np.asarray(stability_norms(policy, params, ENV10, NS, STEPS, EPISODES, KEY, deterministic=False))


def test_shape_and_finite(mad_norms):
    assert mad_norms.shape == (len(NS), EPISODES, STEPS + 1)
    assert np.isfinite(mad_norms).all() and (mad_norms >= 0).all()


def test_no_stability_curves_are_finite():
    policy, params = untrained("no_stability", ENV10, jax.random.PRNGKey(0))
    curves = np.asarray(stability_curves(policy, params, ENV10, NS, 20, 2, KEY, deterministic=False))
    assert curves.shape == (len(NS), 21) and np.isfinite(curves).all()


def test_each_curve_uses_its_own_team_size(mad, mad_norms):
    """Row i is the norm over exactly ``NS[i]`` agents: recomputed here from the episode's states,
    summing only the first N slots, and the padded slots never move."""
    policy, params = mad
    keys = jax.random.split(KEY, (len(NS), EPISODES))
    i, e = 1, 2  # N = 5, the last episode
    n = NS[i]
    states = episode_states(policy, params, ENV10, n, STEPS, keys[i, e], deterministic=False)
    err = np.concatenate([states.agent_pos - states.goal_pos, states.agent_vel], axis=-1)  # (T + 1, A, 4)
    direct = np.sqrt((err[:, :n] ** 2).sum(axis=(1, 2)))
    np.testing.assert_allclose(mad_norms[i, e], direct, rtol=1e-4, atol=1e-6)
    assert np.all(states.agent_pos[:, n:] == 0) and np.all(states.agent_vel[:, n:] == 0)
    assert np.all(states.num_agents == n)
    # at t = 0 the norm is sqrt(sum ||p - g||^2) over the team, so it differs with N
    assert not np.allclose(mad_norms[0, :, 0], mad_norms[-1, :, 0])
    assert mad_norms[-1, :, 0].mean() > mad_norms[0, :, 0].mean()


def test_untrained_mad_gnn_error_decays(mad_norms):
    """The paper's claim (Fig. 1, top): even untrained, with random directions, ours drives the
    error to equilibrium at every N."""
    assert np.all(mad_norms[:, :, -1] < mad_norms[:, :, 0])  # every episode of every N
    for row in mad_norms.mean(axis=1):
        assert summary(row)["ratio"] < 0.1


def test_gif_of_a_fresh_policy(mad, tmp_path):
    policy, params = mad
    path = write_episode_gif(policy, params, ENV10, 2, 4, jax.random.PRNGKey(0), tmp_path / "ep.gif", title="t")
    assert os.path.getsize(path) > 0
    with Image.open(path) as im:
        assert im.n_frames == 5  # t = 0..4
