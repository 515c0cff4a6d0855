"""The environment reproduces the original numpy implementation step for step."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.navigation import EnvParams, reset_to, step


MAX_N = 10  # the largest recorded team: every episode is replayed with max_agents = MAX_N + pad


@functools.lru_cache(maxsize=None)
def rollout_fn(params):
    """One compiled replay per scenario shape (the N of an episode is data, padded to max_agents)."""
    @jax.jit
    def rollout(state, actions, dists):
        def body(s, aw):
            o, s, r, done, *_ = step(jax.random.PRNGKey(0), s, aw[0], params, disturbance=aw[1])
            return s, (s, o, r, r.sum(), done)
        return jax.lax.scan(body, state, (actions, dists))[1]
    return rollout


def replay(ep, pad, dtype_tol):
    """Replay one recorded episode in a scenario of ``MAX_N + pad`` agent slots (so with pad = 0 the
    10-agent episodes run unpadded and the others padded); return the worst error per quantity."""
    N, M = int(ep["n_agents"]), int(ep["n_obstacles"])
    A = MAX_N + pad
    params = EnvParams(max_agents=A, num_obstacles=M)
    # Entity index of the recorded (unpadded) order inside the padded order.
    idx = np.r_[0:N, A:A + N, 2 * A:2 * A + M]
    obs, state = reset_to(params, ep["agent_pos0"], ep["goal_pos"], ep["obstacle_pos"])
    np.testing.assert_allclose(state.agent_vel[:N], ep["agent_vel0"], atol=dtype_tol)
    err = {}

    def check(name, got, want, t):
        got = np.asarray(got, np.float64)
        np.testing.assert_allclose(got, want, atol=dtype_tol, rtol=0, err_msg=f"{name} at t={t}")
        err[name] = max(err.get(name, 0.0), float(np.max(np.abs(got - want), initial=0.0)))

    def check_obs(obs, t):
        check("obs", obs.agent_obs[:N], ep["obs"][t], t)
        ego = np.concatenate([np.asarray(obs.ego_nodes), np.broadcast_to(np.asarray(obs.node_type, np.float64),
                                                                         obs.ego_nodes.shape[:2])[..., None]], -1)
        ego = np.where(np.asarray(obs.agent_mask)[:, None, None] & np.asarray(obs.node_mask)[None, :, None], ego, 0.0)
        check("node_obs", ego[:N][:, idx], ep["node_obs"][t], t)
        ref = ep["adj"][t]
        for i in range(N):  # the recorded adjacency is per ego but the same for every ego
            ref_edges = (ref[i] > 0) & (ref[i] < 1)
            np.testing.assert_array_equal(np.asarray(obs.adj)[np.ix_(idx, idx)], ref_edges, err_msg=f"edges at t={t}")
            check("edge_dist", obs.edges[..., 0][np.ix_(idx, idx)], np.where(ref_edges, ref[i], 0.0), t)
        # padded slots never appear in the graph
        inactive = ~np.asarray(obs.node_mask)
        assert not np.asarray(obs.adj)[inactive].any() and not np.asarray(obs.adj)[:, inactive].any()

    check_obs(jax.device_get(obs), 0)
    T = ep["actions"].shape[0]
    actions = np.zeros((T, A, 2)); actions[:, :N] = ep["actions"]
    dists = np.zeros((T, A, 4)); dists[:, :N] = ep["disturbances"]

    states, obss, rs, teams, dones = jax.device_get(rollout_fn(params)(state, jnp.asarray(actions), jnp.asarray(dists)))
    for t in range(T):
        state, obs = jax.tree.map(lambda x: x[t], (states, obss))
        check("pos", state.agent_pos[:N], ep["agent_pos"][t], t)
        check("vel", state.agent_vel[:N], ep["agent_vel"][t], t)
        check("agent_reward", rs[t, :N], ep["agent_reward"][t], t)
        check("team_reward", teams[t], ep["reward"][t], t)
        check_obs(obs, t + 1)
        assert bool(dones[t]) == (t == T - 1)
        # padded agents stay parked and earn nothing
        np.testing.assert_array_equal(np.asarray(state.agent_pos[N:]), 0.0)
        np.testing.assert_array_equal(np.asarray(rs[t, N:]), 0.0)
    return err


@pytest.mark.parametrize("pad", [0, 4])
def test_matches_reference_x64(reference_episodes, pad):
    with jax.enable_x64(True):
        for ep in reference_episodes:
            replay(ep, pad, 1e-8)


@pytest.mark.parametrize("pad", [0, 3])
def test_matches_reference_float32(reference_episodes, pad):
    for ep in reference_episodes:
        replay(ep, pad, 1e-3)


def test_reference_covers_collisions(reference_episodes):
    """The fixture's collision episodes really exercise the contact penalty."""
    penalised = [ep for ep in reference_episodes if (ep["agent_reward"] < -4).any()]
    assert len(penalised) >= 2
