"""Checks that a network system meets the protocol that the library relies on (``envs.system``).

``check_conformance(system, params)`` runs every check and raises ``AssertionError`` naming the
first property that fails; the test suite runs it for every built-in system and the tutorial's,
and a user runs it on their own system before training on it:

  * shapes and dtypes of ``reset``/``step`` against ``system.spec(params)``;
  * masks: padded agents earn nothing, see nothing and get no base action; the graph links only
    active nodes, without self loops; every active agent sits on an active node;
  * the disturbance: ``w_0 = d(x_0)`` and ``w_t = d(x_t) - d(f_nom(x_{t-1}, u_{t-1}))`` with ``d`` the
    system's ``deviation`` (what the magnitude operator is fed, Corollary 1);
  * one compiled program serves every team size (``num_agents`` is data) under ``jit``/``vmap``;
  * the MAD policy on this system, with arbitrary parameters: a zero disturbance history gives
    ``u = u_base`` exactly, and garbage in the padded slots changes nothing of the active agents'
    actions.
"""
from __future__ import annotations

from typing import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs.system import GraphObs, check_system


def _expect(cond, what: str):
    if not bool(cond):
        raise AssertionError(what)


def check_shapes(system, params, obs: GraphObs, reward=None) -> None:
    spec = system.spec(params)
    A, E = spec.max_agents, spec.num_nodes
    want = {"agent_obs": (A, spec.obs_dim), "nodes": (E, spec.node_dim), "node_type": (E,), "node_mask": (E,),
            "adj": (E, E), "edges": (E, E, spec.edge_dim), "frame": (E, spec.node_dim), "agent_node": (A,),
            "agent_mask": (A,), "disturbance": (A, spec.disturbance_dim), "u_base": (A, spec.action_dim), "t": ()}
    for name, shape in want.items():
        try:
            chex.assert_shape(getattr(obs, name), shape)
        except AssertionError as e:
            raise AssertionError(f"{system.name}: GraphObs.{name} does not have the spec's shape: {e}") from None
    for name in ("node_mask", "adj", "agent_mask"):
        _expect(getattr(obs, name).dtype == jnp.bool_, f"{system.name}: GraphObs.{name} must be bool")
    for name in ("node_type", "agent_node", "t"):
        _expect(jnp.issubdtype(getattr(obs, name).dtype, jnp.integer), f"{system.name}: GraphObs.{name} must be int")
    if reward is not None:
        _expect(tuple(reward.shape) == (A,), f"{system.name}: step's reward has shape {reward.shape}, want ({A},)")


def check_masks(system, params, obs: GraphObs, reward=None) -> None:
    o = jax.device_get(obs)
    spec = system.spec(params)
    am, nm = np.asarray(o.agent_mask), np.asarray(o.node_mask)
    node = np.asarray(o.agent_node)
    _expect(np.all((0 <= node) & (node < spec.num_nodes)), f"{system.name}: agent_node out of [0, num_nodes)")
    _expect(np.all(nm[node[am]]), f"{system.name}: an active agent's node is not active")
    _expect(len(set(node[am].tolist())) == am.sum(), f"{system.name}: two active agents share a node")
    adj = np.asarray(o.adj)
    _expect(not adj[~nm].any() and not adj[:, ~nm].any(), f"{system.name}: the graph links an inactive node")
    _expect(not np.diag(adj).any(), f"{system.name}: the graph has self loops (the GNNs add their own)")
    _expect(np.all(np.asarray(o.nodes)[~nm] == 0), f"{system.name}: inactive nodes have nonzero features")
    _expect(np.all(np.asarray(o.edges)[~adj] == 0), f"{system.name}: edge features off the graph are nonzero")
    _expect(np.all((0 <= np.asarray(o.node_type)) & (np.asarray(o.node_type) < spec.num_node_types)),
            f"{system.name}: node_type out of [0, num_node_types)")
    for name in ("agent_obs", "disturbance", "u_base"):
        _expect(np.all(np.asarray(getattr(o, name))[~am] == 0), f"{system.name}: padded agents have nonzero {name}")
    for name in ("agent_obs", "nodes", "edges", "frame", "disturbance", "u_base"):
        _expect(np.all(np.isfinite(np.asarray(getattr(o, name)))), f"{system.name}: GraphObs.{name} is not finite")
    if reward is not None:
        r = np.asarray(reward)
        _expect(np.all(r[~am] == 0), f"{system.name}: padded agents earn a reward")
        _expect(np.all(np.isfinite(r)), f"{system.name}: the reward is not finite")


def check_disturbance(system, params, key, num_agents: int, steps: int = 3) -> None:
    """``w_0 = d(x_0)`` and ``w_t = d(x_t) - d(f_nom(x_{t-1}, u_{t-1}))``, ``d = system.deviation``."""
    spec = system.spec(params)
    k0, k1 = jax.random.split(key)
    # jitted, each a program of its own: op by op is slower
    reset = jax.jit(lambda k, n: system.reset(k, params, n))
    deviation = jax.jit(lambda s: system.deviation(s, params))
    predict = jax.jit(lambda s, a: system.deviation(system.nominal_model(s, a, params), params))
    step = jax.jit(lambda k, s, a: system.step(k, s, a, params))
    obs, state = reset(k0, num_agents)
    np.testing.assert_allclose(obs.disturbance, deviation(state), atol=1e-5,
                               err_msg=f"{system.name}: w_0 must be the initial deviation x_0 - x*")
    for k in jax.random.split(k1, steps):
        action = jax.random.normal(k, (spec.max_agents, spec.action_dim)) * obs.agent_mask[:, None]
        prev = state
        obs, state, *_ = step(k, state, action)
        w = deviation(state) - predict(prev, action)
        np.testing.assert_allclose(obs.disturbance, w, atol=1e-4,
                                   err_msg=f"{system.name}: obs.disturbance is not e(x_t) - e(f_nom(x_t-1, u_t-1))")


def check_team_sizes(system, params, key, sizes: Sequence[int]) -> None:
    """One compiled program serves every team size; padded agents stay inert through an episode."""
    spec = system.spec(params)

    @jax.jit
    def episode(key, n):
        k0, k1 = jax.random.split(key)
        obs, state = system.reset(k0, params, n)

        def body(c, k):
            obs, state = c
            a = jax.random.uniform(k, (spec.max_agents, spec.action_dim), minval=-1.0, maxval=1.0)
            obs, state, r, done, _ = system.step(k, state, a, params)
            return (obs, state), (obs, r, done)

        return jax.lax.scan(body, (obs, state), jax.random.split(k1, spec.episode_length))[1]

    keys = jax.random.split(key, len(sizes))
    batched = jax.vmap(episode)(keys, jnp.asarray(sizes, jnp.int32))
    for i, n in enumerate(sizes):
        obs_t, r_t, done_t = jax.tree.map(lambda x: x[i], batched)
        _expect(int(obs_t.agent_mask[0].sum()) == n, f"{system.name}: {n} agents requested, "
                                                     f"{int(obs_t.agent_mask[0].sum())} active")
        for t in (0, spec.episode_length - 1):
            one = jax.tree.map(lambda x: x[t], (obs_t, r_t))
            check_shapes(system, params, one[0], one[1])
            check_masks(system, params, one[0], one[1])
        d = np.asarray(done_t)
        _expect(d[-1] and not d[:-1].any(), f"{system.name}: done must be true at the last step only")
    for n in sizes:  # unbatched, the same program for every size
        episode(keys[0], jnp.int32(n))
    _expect(episode._cache_size() <= 2, f"{system.name}: a new team size compiled a new program")


def any_parameters(policy, key, scale: float = 0.5):
    """Parameters of ``policy`` drawn uniformly in ``[-scale, scale]``, in the shapes of
    ``policy.init`` (which is traced, never compiled): arbitrary parameters, for properties that
    hold for every parameter (Corollary 1's ``u = u_base`` at ``w = 0``, padding). Cheap to compile,
    where the init's truncated normals compile for 10-20 s on a CPU."""
    leaves, tree = jax.tree.flatten(jax.eval_shape(policy.init, key))
    ends = np.cumsum([x.size for x in leaves])

    @jax.jit
    def draw(key):  # one draw for all leaves, cut into them: one random-bits kernel to compile
        flat = jax.random.uniform(key, (int(ends[-1]),), jnp.float32, -scale, scale)
        return jax.tree.unflatten(tree, [flat[e - x.size:e].reshape(x.shape).astype(x.dtype)
                                         for e, x in zip(ends, leaves)])

    return draw(key)


def check_policy(system, params, key, num_agents: int, steps: int = 4) -> None:
    """The MAD policy on this system, with arbitrary parameters (``any_parameters``): ``w = 0`` gives
    ``u = u_base`` exactly, and padding is inert."""
    from mad_gnn.policy import PolicyConfig, make_policy

    spec = system.spec(params)
    policy = make_policy(PolicyConfig(), spec)
    k_init, k_reset, k_act = jax.random.split(key, 3)
    theta = any_parameters(policy, k_init)
    obs, _ = jax.jit(lambda k, n: system.reset(k, params, n))(k_reset, num_agents)  # jitted: op by op is slower

    @jax.jit
    def actions(obs_seq, key):
        def body(carry, xs):
            o, k = xs
            carry, rec = policy.act(theta, carry, o, k)
            return carry, rec
        return jax.lax.scan(body, policy.initial_carry(), (obs_seq, jax.random.split(key, steps)))[1]

    seq = jax.tree.map(lambda x: jnp.stack([x] * steps), obs)
    seq = seq.replace(t=jnp.arange(steps, dtype=jnp.int32))
    quiet = actions(seq.replace(disturbance=jnp.zeros_like(seq.disturbance)), k_act)
    np.testing.assert_array_equal(np.asarray(quiet.action), np.asarray(policy.config.kp * seq.u_base),
                                  err_msg=f"{system.name}: with w = 0 the action must be u_base exactly")
    # padding: garbage in every padded slot leaves the active agents' actions as they were
    am, nm = seq.agent_mask[..., None], seq.node_mask[..., None]
    noisy = seq.replace(agent_obs=jnp.where(am, seq.agent_obs, 7.0), disturbance=jnp.where(am, seq.disturbance, -3.0),
                        nodes=jnp.where(nm, seq.nodes, 5.0), frame=jnp.where(nm, seq.frame, 2.0),
                        u_base=jnp.where(am, seq.u_base, 9.0))
    clean, dirty = actions(seq, k_act), actions(noisy, k_act)
    mask = np.asarray(seq.agent_mask)
    np.testing.assert_allclose(np.asarray(dirty.action)[mask], np.asarray(clean.action)[mask], atol=1e-5,
                               err_msg=f"{system.name}: padded slots leak into the active agents' actions")


def check_conformance(system, params=None, sizes: Sequence[int] | None = None, seed: int = 0) -> None:
    """Every check above; ``sizes`` (default: 1, a middle size and ``max_agents``) are the team sizes tried."""
    check_system(system)
    params = system.default_params() if params is None else params
    spec = system.spec(params)
    A = spec.max_agents
    sizes = sorted({1, max(1, A // 2), A}) if sizes is None else list(sizes)
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    check_team_sizes(system, params, keys[0], sizes)
    check_disturbance(system, params, keys[1], sizes[-1])
    check_policy(system, params, keys[2], sizes[0] if len(sizes) == 1 else sizes[-2])
