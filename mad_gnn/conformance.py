"""Checks that a network system meets the protocol that the library relies on (``envs.system``).

``check_conformance(system, params)`` runs every check and raises ``AssertionError`` naming the
first property that fails; the test suite runs it for every built-in system and the tutorial's,
and a user runs it on their own system before training on it:

  * Assumption 1 (``check_base_controller``): from 8 reset states at the largest team size tried,
    the nominal model under the base controller alone, ``x_{t+1} = f_nom(x_t, u_base(x_t))``,
    takes every start's error-state norm below half its initial value in ``max(100, 4 T)`` steps
    (``T`` the episode length), finite all along;
  * shapes and dtypes of the observations of ``reset`` and ``step``, and of the reward, against
    ``system.spec(params)``: at every team size tried, at reset and after an episode's first and
    last steps;
  * masks, at the same sizes and times: padded agents earn nothing, see nothing (zero
    ``agent_obs`` and ``disturbance``) and get no base action; the graph (dense, neighbour lists,
    or both, and then the lists hold only the dense graph's links) links only active nodes,
    without self loops, and has no edge features off it; inactive nodes have zero features; every
    active agent sits on an active node of its own; node types are in range; every observed array
    and the reward are finite; ``done`` is true at the last step only;
  * the disturbance, at reset and over 3 steps at the largest size: ``w_0 = d(x_0)`` and
    ``w_t = d(x_t) - d(f_nom(x_{t-1}, u_{t-1}))`` with ``d`` the system's ``deviation`` (what the
    magnitude operator is fed, Corollary 1); ``obs.u_base`` is ``base_controller`` of the state,
    and the error state is zero in padded slots;
  * one compiled program serves every team size (``num_agents`` is data) under ``jit``/``vmap``;
  * the MAD policy on this system, with arbitrary parameters: a zero disturbance history gives
    ``u = u_base`` exactly, and garbage in the padded slots changes nothing of the active agents'
    actions.

``check_spec(system, params)``, the shapes and dtypes of the first observation only, from
``jax.eval_shape`` (nothing compiles), raises ``ValueError``; ``mad_gnn.ppo.make_trainer`` runs it
before it builds the networks from the spec.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs.system import GraphObs, check_system


def _expect(cond, what: str):
    if not bool(cond):
        raise AssertionError(what)


# GraphObs field -> its shape in the spec's fields
_SPEC_SHAPES = {
    "agent_obs": ("max_agents", "obs_dim"),
    "nodes": ("num_nodes", "node_dim"),
    "node_type": ("num_nodes",),
    "node_mask": ("num_nodes",),
    "adj": ("num_nodes", "num_nodes"),
    "edges": ("num_nodes", "num_nodes", "edge_dim"),
    "frame": ("num_nodes", "node_dim"),
    "agent_node": ("max_agents",),
    "agent_mask": ("max_agents",),
    "disturbance": ("max_agents", "disturbance_dim"),
    "u_base": ("max_agents", "action_dim"),
    "t": (),
}


def check_shapes(system, params, obs: GraphObs, reward=None) -> None:
    """Every ``GraphObs`` field (arrays or ``jax.ShapeDtypeStruct``s) has the shape that
    ``system.spec(params)`` sets, masks are bool and indices int; ``reward`` is ``(max_agents,)``.
    The graph is dense (``adj``, ``edges``), neighbour lists, or both, never neither."""
    spec = system.spec(params)
    _expect(
        (obs.adj is None) == (obs.edges is None),
        f"{system.name}: GraphObs.adj and GraphObs.edges are given together or not at all",
    )
    _expect(
        obs.adj is not None or obs.neighbours is not None,
        f"{system.name}: GraphObs has no graph (neither adj nor neighbours)",
    )
    if obs.neighbours is not None:
        check_neighbour_shapes(system, spec, obs.neighbours)
    for name, dims in _SPEC_SHAPES.items():
        if getattr(obs, name) is None:
            continue
        got, want = tuple(getattr(obs, name).shape), tuple(int(getattr(spec, d)) for d in dims)
        _expect(
            got == want,
            f"{system.name}: GraphObs.{name} has shape {got}, but system.spec(params) gives "
            f"{want} = ({', '.join(dims)}{',' if len(dims) == 1 else ''})",
        )
    for name in ("node_mask", "adj", "agent_mask"):
        if getattr(obs, name) is None:
            continue
        dtype = getattr(obs, name).dtype
        _expect(dtype == jnp.bool_, f"{system.name}: GraphObs.{name} must be bool, got {dtype}")
    for name in ("node_type", "agent_node", "t"):
        dtype = getattr(obs, name).dtype
        _expect(jnp.issubdtype(dtype, jnp.integer), f"{system.name}: GraphObs.{name} must be int, got {dtype}")
    if reward is not None:
        _expect(
            tuple(reward.shape) == (spec.max_agents,),
            f"{system.name}: step's reward has shape {tuple(reward.shape)}, want ({spec.max_agents},)",
        )


def check_neighbour_shapes(system, spec, nb) -> None:
    """``GraphObs.neighbours``: ``index``/``valid`` ``(num_nodes, K)`` int / bool, ``edges``
    ``(num_nodes, K, edge_dim)``, ``overflow`` ``(num_nodes,)`` int."""
    e = int(spec.num_nodes)
    k = nb.index.shape[-1] if len(nb.index.shape) == 2 else None
    want = {"index": (e, k), "valid": (e, k), "edges": (e, k, int(spec.edge_dim)), "overflow": (e,)}
    for name, shape in want.items():
        got = tuple(getattr(nb, name).shape)
        _expect(
            k is not None and got == shape,
            f"{system.name}: GraphObs.neighbours.{name} has shape {got}, want {shape} (num_nodes, K...)",
        )
    _expect(nb.valid.dtype == jnp.bool_, f"{system.name}: GraphObs.neighbours.valid must be bool")
    for name in ("index", "overflow"):
        dtype = getattr(nb, name).dtype
        _expect(jnp.issubdtype(dtype, jnp.integer), f"{system.name}: GraphObs.neighbours.{name} must be int")


def check_spec(system, params) -> None:
    """The spec against the first observation, before anything is built from the spec: the shapes
    and dtypes of ``system.reset``'s observation (``jax.eval_shape``: traced, nothing compiles)
    against ``system.spec(params)``, as ``check_shapes`` checks them. Raises ``ValueError`` naming
    the field, the spec's shape and the observed one."""
    check_system(system)
    system.spec(params)  # a spec that cannot be built says so by its own message
    key = jax.eval_shape(lambda: jax.random.PRNGKey(0))
    n = jax.ShapeDtypeStruct((), jnp.int32)  # traced, as in training: any team size up to max_agents
    obs, _ = jax.eval_shape(lambda k, n: system.reset(k, params, n), key, n)
    try:
        check_shapes(system, params, obs)
    except AssertionError as e:
        raise ValueError(
            f"{e} (the first observation, system.reset, does not match the spec the networks "
            f"are built from: fix {type(system).__name__}.spec or the observation)"
        ) from None


def check_masks(system, params, obs: GraphObs, reward=None) -> None:
    o = jax.device_get(obs)
    spec = system.spec(params)
    am, nm = np.asarray(o.agent_mask), np.asarray(o.node_mask)
    node = np.asarray(o.agent_node)
    _expect(np.all((0 <= node) & (node < spec.num_nodes)), f"{system.name}: agent_node out of [0, num_nodes)")
    _expect(np.all(nm[node[am]]), f"{system.name}: an active agent's node is not active")
    _expect(len(set(node[am].tolist())) == am.sum(), f"{system.name}: two active agents share a node")
    if o.adj is not None:
        adj = np.asarray(o.adj)
        _expect(not adj[~nm].any() and not adj[:, ~nm].any(), f"{system.name}: the graph links an inactive node")
        _expect(not np.diag(adj).any(), f"{system.name}: the graph has self loops (the GNNs add their own)")
        _expect(np.all(np.asarray(o.edges)[~adj] == 0), f"{system.name}: edge features off the graph are nonzero")
    if o.neighbours is not None:
        check_neighbour_masks(system, o.neighbours, nm, None if o.adj is None else np.asarray(o.adj))
    _expect(np.all(np.asarray(o.nodes)[~nm] == 0), f"{system.name}: inactive nodes have nonzero features")
    _expect(
        np.all((0 <= np.asarray(o.node_type)) & (np.asarray(o.node_type) < spec.num_node_types)),
        f"{system.name}: node_type out of [0, num_node_types)",
    )
    for name in ("agent_obs", "disturbance", "u_base"):
        _expect(np.all(np.asarray(getattr(o, name))[~am] == 0), f"{system.name}: padded agents have nonzero {name}")
    for name in ("agent_obs", "nodes", "edges", "frame", "disturbance", "u_base"):
        if getattr(o, name) is None:
            continue
        _expect(np.all(np.isfinite(np.asarray(getattr(o, name)))), f"{system.name}: GraphObs.{name} is not finite")
    if reward is not None:
        r = np.asarray(reward)
        _expect(np.all(r[~am] == 0), f"{system.name}: padded agents earn a reward")
        _expect(np.all(np.isfinite(r)), f"{system.name}: the reward is not finite")


def check_disturbance(system, params, key, num_agents: int, steps: int = 3) -> None:
    """``w_0 = d(x_0)`` and ``w_t = d(x_t) - d(f_nom(x_{t-1}, u_{t-1}))``, ``d = system.deviation``;
    ``obs.u_base`` is ``system.base_controller`` of the state, the error state zero in padded slots."""
    spec = system.spec(params)
    k0, k1 = jax.random.split(key)
    # jitted, each a program of its own: op by op is slower
    reset = jax.jit(lambda k, n: system.reset(k, params, n))
    deviation = jax.jit(lambda s: system.deviation(s, params))
    predict = jax.jit(lambda s, a: system.deviation(system.nominal_model(s, a, params), params))
    step = jax.jit(lambda k, s, a: system.step(k, s, a, params))
    base_and_error = jax.jit(lambda s: (system.base_controller(s, params), system.error_state(s, params)))

    def check_state(obs, state, when):
        u, e = base_and_error(state)
        np.testing.assert_allclose(
            obs.u_base,
            u,
            atol=1e-5,
            err_msg=f"{system.name}: obs.u_base {when} is not "
            "system.base_controller(state, params), the controller Assumption 1 is about",
        )
        _expect(
            np.all(np.asarray(e)[~np.asarray(obs.agent_mask)] == 0),
            f"{system.name}: the error state {when} is nonzero in padded slots",
        )

    obs, state = reset(k0, num_agents)
    np.testing.assert_allclose(
        obs.disturbance,
        deviation(state),
        atol=1e-5,
        err_msg=f"{system.name}: w_0 must be the initial deviation x_0 - x*",
    )
    check_state(obs, state, "at reset")
    for i, k in enumerate(jax.random.split(k1, steps)):
        action = jax.random.normal(k, (spec.max_agents, spec.action_dim)) * obs.agent_mask[:, None]
        prev = state
        obs, state, *_ = step(k, state, action)
        w = deviation(state) - predict(prev, action)
        np.testing.assert_allclose(
            obs.disturbance,
            w,
            atol=1e-4,
            err_msg=f"{system.name}: obs.disturbance is not e(x_t) - e(f_nom(x_t-1, u_t-1))",
        )
        check_state(obs, state, f"after step {i + 1}")


def check_team_sizes(system, params, key, sizes: Sequence[int]) -> None:
    """One compiled program serves every team size; shapes and masks hold at reset and through an
    episode (padded agents stay inert)."""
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

        return obs, jax.lax.scan(body, (obs, state), jax.random.split(k1, spec.episode_length))[1]

    keys = jax.random.split(key, len(sizes))
    batched = jax.device_get(jax.vmap(episode)(keys, jnp.asarray(sizes, jnp.int32)))
    for i, n in enumerate(sizes):
        obs_0, (obs_t, r_t, done_t) = jax.tree.map(lambda x: x[i], batched)
        for o, when in ((obs_0, "at reset"), (jax.tree.map(lambda x: x[0], obs_t), "after a step")):
            _expect(
                int(o.agent_mask.sum()) == n,
                f"{system.name}: {n} agents requested, {int(o.agent_mask.sum())} active {when}",
            )
        try:
            check_shapes(system, params, obs_0)
            check_masks(system, params, obs_0)
        except AssertionError as e:
            raise AssertionError(f"{e} (the reset observation, {n} of {spec.max_agents} agents)") from None
        for t in (0, spec.episode_length - 1):
            one = jax.tree.map(lambda x: x[t], (obs_t, r_t))
            try:
                check_shapes(system, params, one[0], one[1])
                check_masks(system, params, one[0], one[1])
            except AssertionError as e:
                raise AssertionError(f"{e} (after step {t + 1}, {n} of {spec.max_agents} agents)") from None
        d = np.asarray(done_t)
        _expect(d[-1] and not d[:-1].any(), f"{system.name}: done must be true at the last step only")
    for n in sizes:  # unbatched, the same program for every size
        episode(keys[0], jnp.int32(n))
    _expect(episode._cache_size() <= 2, f"{system.name}: a new team size compiled a new program")


BASE_STARTS = 8  # reset states the base controller is tried from
BASE_MAX_RATIO = 0.5  # the error state's norm must fall below this fraction of its initial value ...


def base_horizon(spec) -> int:
    """... within this many steps: four episodes, at least 100 steps."""
    return max(100, 4 * spec.episode_length)


def check_base_controller(
    system,
    params,
    key,
    num_agents: int,
    num_starts: int = BASE_STARTS,
    horizon: int | None = None,
    max_ratio: float = BASE_MAX_RATIO,
) -> float:
    """Assumption 1: the base controller alone stabilises the nominal plant. From ``num_starts``
    reset states of ``num_agents`` agents (vmapped), ``x_{t+1} = f_nom(x_t, u_base(x_t))`` (the
    disturbance off) for ``horizon`` steps (default ``base_horizon``) must bring every start's
    error-state norm ``||e(x_T)|| / ||e(x_0)||`` below ``max_ratio``, finite at every step. One
    compiled program (a ``lax.scan``). Returns the worst start's ratio. The nominal plant is that of
    ``system.nominal_scenario(params)``: the error state of a scenario with faults is measured about
    the faulted plant's equilibrium, which the model knows nothing of."""
    params = system.nominal_scenario(params)
    spec = system.spec(params)
    horizon = base_horizon(spec) if horizon is None else int(horizon)

    @jax.jit
    def decay(keys, n):
        def one(k):
            _, state = system.reset(k, params, n)
            norm = lambda s: jnp.linalg.norm(system.error_state(s, params))  # noqa: E731

            def body(c, _):
                s, finite = c
                s = system.nominal_model(s, system.base_controller(s, params), params)
                return (s, finite & jnp.isfinite(norm(s))), None

            (end, finite), _ = jax.lax.scan(body, (state, jnp.isfinite(norm(state))), None, length=horizon)
            return norm(state), norm(end), finite

        return jax.vmap(one)(keys)

    e0, e1, finite = jax.device_get(decay(jax.random.split(key, num_starts), jnp.int32(num_agents)))
    e0, e1 = np.asarray(e0, np.float64), np.asarray(e1, np.float64)
    # ||e(x_T)|| / ||e(x_0)||; a start at e = 0 must stay there; a non-finite step fails the start
    ratio = np.divide(e1, e0, out=np.where(e1 == 0, 0.0, np.inf), where=e0 > 0)
    ratio = np.where(np.asarray(finite, bool), ratio, np.nan)
    worst = float(np.max(ratio))  # nan if any start went non-finite
    what = (
        f"{system.name}: the base controller does not stabilise the nominal plant (Assumption 1): under "
        f"x_t+1 = nominal_model(x_t, base_controller(x_t)), from {num_starts} reset states of {num_agents} "
        f"agents, "
    )
    why = (
        "; the guarantee (Corollary 1: the MAD policy is stable because the base controller stabilises the "
        "plant) needs a base controller that brings the error state to 0 on its own"
    )
    bad = int(np.sum(np.isnan(ratio)))
    _expect(
        bad == 0,
        what + f"the error state became non-finite (inf/nan) within T = {horizon} steps in {bad} "
        f"of them (the loop diverges)" + why,
    )
    _expect(
        worst < max_ratio,
        what + f"the error state's norm ||e(x_T)|| / ||e(x_0)|| reached {worst:.3g} after "
        f"T = {horizon} steps (it must fall below {max_ratio})" + why,
    )
    return worst


def any_parameters(policy, key, scale: float = 0.5):
    """Parameters of ``policy`` drawn uniformly in ``[-scale, scale]``, in the shapes of
    ``policy.init`` (which is traced, never compiled): arbitrary parameters, for properties that
    hold for every parameter (Corollary 1's ``u = u_base`` at ``w = 0``, padding). One uniform draw,
    cheaper to compile than the init's truncated normals (docs/design_choices.md, "Implementation
    choices measured for speed")."""
    leaves, tree = jax.tree.flatten(jax.eval_shape(policy.init, key))
    ends = np.cumsum([x.size for x in leaves])

    @jax.jit
    def draw(key):  # one draw for all leaves, cut into them: one random-bits kernel to compile
        flat = jax.random.uniform(key, (int(ends[-1]),), jnp.float32, -scale, scale)
        return jax.tree.unflatten(
            tree, [flat[e - x.size : e].reshape(x.shape).astype(x.dtype) for e, x in zip(ends, leaves)]
        )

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
    np.testing.assert_array_equal(
        np.asarray(quiet.action),
        np.asarray(policy.config.kp * seq.u_base),
        err_msg=f"{system.name}: with w = 0 the action must be u_base exactly",
    )
    # padding: garbage in every padded slot leaves the active agents' actions as they were
    am, nm = seq.agent_mask[..., None], seq.node_mask[..., None]
    noisy = seq.replace(
        agent_obs=jnp.where(am, seq.agent_obs, 7.0),
        disturbance=jnp.where(am, seq.disturbance, -3.0),
        nodes=jnp.where(nm, seq.nodes, 5.0),
        frame=jnp.where(nm, seq.frame, 2.0),
        u_base=jnp.where(am, seq.u_base, 9.0),
    )
    clean, dirty = actions(seq, k_act), actions(noisy, k_act)
    mask = np.asarray(seq.agent_mask)
    np.testing.assert_allclose(
        np.asarray(dirty.action)[mask],
        np.asarray(clean.action)[mask],
        atol=1e-5,
        err_msg=f"{system.name}: padded slots leak into the active agents' actions",
    )


def check_conformance(system, params=None, sizes: Sequence[int] | None = None, seed: int = 0) -> None:
    """Every check above; ``sizes`` (default: 1, a middle size and ``max_agents``) are the team sizes
    tried. The base controller is checked first: one cheap program, and what the guarantee rests on."""
    check_system(system)
    params = system.default_params() if params is None else params
    spec = system.spec(params)
    A = spec.max_agents
    sizes = sorted({1, max(1, A // 2), A}) if sizes is None else list(sizes)
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    check_base_controller(system, params, jax.random.fold_in(jax.random.PRNGKey(seed), 3), max(sizes))
    check_team_sizes(system, params, keys[0], sizes)
    check_disturbance(system, params, keys[1], sizes[-1])
    check_policy(system, params, keys[2], sizes[0] if len(sizes) == 1 else sizes[-2])


def check_neighbour_masks(system, nb, node_mask: np.ndarray, adj=None) -> None:
    """The neighbour lists link active nodes only, without self loops or repeats, pad with zeros, count
    their overflow only at active nodes and, beside a dense ``adj``, hold only its links."""
    index, valid = np.asarray(nb.index), np.asarray(nb.valid)
    e = node_mask.shape[0]
    _expect(np.all((0 <= index[valid]) & (index[valid] < e)), f"{system.name}: a neighbour index is out of [0, E)")
    receiver = np.broadcast_to(np.arange(e)[:, None], index.shape)
    _expect(
        np.all(node_mask[receiver[valid]]) and np.all(node_mask[index[valid]]),
        f"{system.name}: the neighbour lists link an inactive node",
    )
    _expect(not np.any(index[valid] == receiver[valid]), f"{system.name}: the neighbour lists have self loops")
    pairs = receiver[valid].astype(np.int64) * e + index[valid]
    _expect(len(np.unique(pairs)) == len(pairs), f"{system.name}: a neighbour list names a sender twice")
    _expect(np.all(np.asarray(nb.edges)[~valid] == 0), f"{system.name}: padded neighbour entries have nonzero edges")
    _expect(np.all(np.isfinite(np.asarray(nb.edges))), f"{system.name}: GraphObs.neighbours.edges is not finite")
    overflow = np.asarray(nb.overflow)
    _expect(np.all(overflow >= 0) and not overflow[~node_mask].any(), f"{system.name}: a bad neighbour overflow count")
    if adj is not None:
        _expect(np.all(adj[receiver[valid], index[valid]]), f"{system.name}: the neighbour lists hold a link adj lacks")
