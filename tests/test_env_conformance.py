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
    idx = np.r_[0:N, A : A + N, 2 * A : 2 * A + M]
    obs, state = reset_to(params, ep["agent_pos0"], ep["goal_pos"], ep["obstacle_pos"])
    np.testing.assert_allclose(state.agent_vel[:N], ep["agent_vel0"], atol=dtype_tol)
    err = {}

    def check(name, got, want, t):
        got = np.asarray(got, np.float64)
        np.testing.assert_allclose(got, want, atol=dtype_tol, rtol=0, err_msg=f"{name} at t={t}")
        err[name] = max(err.get(name, 0.0), float(np.max(np.abs(got - want), initial=0.0)))

    def check_obs(obs, t):
        check("obs", obs.agent_obs[:N], ep["obs"][t], t)
        ego = np.concatenate(
            [
                np.asarray(obs.ego_nodes),
                np.broadcast_to(np.asarray(obs.node_type, np.float64), obs.ego_nodes.shape[:2])[..., None],
            ],
            -1,
        )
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
    actions = np.zeros((T, A, 2))
    actions[:, :N] = ep["actions"]
    dists = np.zeros((T, A, 4))
    dists[:, :N] = ep["disturbances"]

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


# --------------------------------------------------------------------------------------------
# mad_gnn.conformance refuses what the guarantee cannot hold for (the built-in systems pass it:
# tests/test_system_protocol.py; the tutorial's ring: tests/test_docs.py)

import dataclasses  # noqa: E402
import pathlib  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402

from envs import registry  # noqa: E402
from mad_gnn.config import TrainConfig  # noqa: E402
from mad_gnn.conformance import check_base_controller, check_conformance, check_spec  # noqa: E402
from mad_gnn.ppo import make_train  # noqa: E402

SMALL = {
    "navigation": dict(max_agents=4, num_obstacles=2, episode_length=6),
    "power_grid": dict(max_agents=5, episode_length=6, substeps=4),
}


@functools.lru_cache(maxsize=None)
def tutorial():
    """The tutorial's ``Ring`` and ``RingParams`` (docs/bring_your_own_system.md, its first code block)."""
    page = pathlib.Path(__file__).resolve().parents[1] / "docs" / "bring_your_own_system.md"
    namespace = {"__name__": "docs.bring_your_own_system"}
    exec(re.search(r"^```python\n(.*?)^```", page.read_text(), re.M | re.S).group(1), namespace)
    return namespace["Ring"], namespace["RingParams"]


def flipped(base):
    """``base`` with its base controller's sign flipped (``-u_base``): the plant is then unstable.
    ``GraphObs.u_base`` stays the method's: negated here where the system fills it by a function of
    its module (the built-in systems), left alone where it calls the method (the ring)."""
    calls_method = base.__name__ == "Ring"

    class Flipped(base):
        name = f"flipped_{base.name}"

        def base_controller(self, state, params):
            return -super().base_controller(state, params)

        def reset(self, key, params, num_agents):
            obs, state = super().reset(key, params, num_agents)
            return (obs if calls_method else obs.replace(u_base=-obs.u_base)), state

        def step(self, key, state, action, params):
            obs, *rest = super().step(key, state, action, params)
            return (obs if calls_method else obs.replace(u_base=-obs.u_base), *rest)

    return Flipped()


def systems():
    ring, ring_params = tutorial()
    yield "ring", ring, ring_params()
    for name, kw in SMALL.items():
        system = registry.get(name)
        yield name, type(system), system.default_params(**kw)


@pytest.mark.parametrize("name", ["ring", *SMALL])
def test_a_sign_flipped_base_controller_is_refused(name):
    """Assumption 1: the base controller alone must bring the nominal plant's error state to 0; with
    ``-u_base`` the plant is unstable and ``check_conformance`` refuses it, naming what fails."""
    cls, params = next((c, p) for n, c, p in systems() if n == name)
    good = check_base_controller(cls(), params, jax.random.PRNGKey(0), 4)
    assert good < 0.05, good  # measured (worst of 8 starts): ring 2e-4, navigation 3e-6, power grid 7e-5
    with pytest.raises(
        AssertionError,
        match=r"flipped_.*does not stabilise the nominal plant \(Assumption 1\).*"
        r"(reached \d+(\.\d+)?(e\+\d+)? after T = \d+ steps|non-finite)",
    ):
        check_conformance(flipped(cls), params, sizes=(1, 4))


def test_ieee39_base_controller_stabilises():
    pg = registry.get("power_grid")
    assert check_base_controller(pg, pg.default_params(instance="ieee39"), jax.random.PRNGKey(0), 10) < 0.05


def test_a_diverging_base_controller_is_refused_not_passed():
    """A loop that overflows to inf/nan fails the check (nan < 0.5 is false, but so is its negation)."""
    ring, ring_params = tutorial()
    with pytest.raises(AssertionError, match="non-finite"):
        check_base_controller(flipped(ring), ring_params(), jax.random.PRNGKey(0), 4, horizon=4000)


def test_a_reset_with_nonzero_padding_is_refused():
    """The masks are checked on the reset observation too, not only after a step."""
    ring, ring_params = tutorial()

    class Leaky(ring):
        def reset(self, key, params, num_agents):
            obs, state = super().reset(key, params, num_agents)
            return obs.replace(agent_obs=obs.agent_obs.at[-1].set(1.0)), state  # the last slot, padded below max

    with pytest.raises(AssertionError, match=r"padded agents have nonzero agent_obs \(the reset observation, 1 of 6"):
        check_conformance(Leaky(), ring_params(), sizes=(1, 6))


def test_a_wrong_spec_is_refused_before_anything_compiles():
    """``make_train`` checks the spec against the first observation (``jax.eval_shape``) before it
    builds the networks: a clear ValueError instead of Flax's ``ScopeParamShapeError``."""
    nav_cls = type(registry.get("navigation"))

    class Wrong(nav_cls):
        def spec(self, params):
            return dataclasses.replace(super().spec(params), obs_dim=7)

    params = EnvParams(max_agents=3, num_obstacles=1)
    config = TrainConfig(env=params, num_agents=2, num_envs=4, num_minibatches=2, total_env_steps=4 * 25)
    start = time.perf_counter()
    with pytest.raises(
        ValueError,
        match=r"GraphObs.agent_obs has shape \(3, 6\), but system.spec\(params\) gives "
        r"\(3, 7\) = \(max_agents, obs_dim\)",
    ):
        make_train(config, system=Wrong())
    assert time.perf_counter() - start < 5  # traced, not compiled (the trainer compiles for 20 s or more)
    check_spec(nav_cls(), params)  # the right spec passes
