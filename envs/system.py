"""The network-system protocol: what a system provides so that ``mad_gnn`` can control it.

The paper's class (Problem Formulation, eq. 1): N subsystems coupled over a dynamics graph G_d,

    x_t^[i] = f^[i](x_{t-1}^{N_d(i)}, u_{t-1}^[i]) + w_t^[i],       w_0 = x_0,

pre-stabilised by a base controller (Assumption 1) and controlled over a communication graph G_c.
A system implements ``NetworkSystem``: pure ``reset`` and ``step`` in gymnax's order (observation
first), its parameters as a pytree (a frozen ``flax.struct`` dataclass, so a sweep over model
mismatch is a ``vmap``), and a ``SystemSpec`` of the sizes the networks are built from.

Padding. Every array has a static shape set by the parameters (``max_agents`` agent slots, ``E``
graph nodes); the number of active agents is *data* (``reset``'s ``num_agents``), so one compiled
program serves every team size up to ``max_agents``. Padded agents and nodes are inert: masked out
of the graph, zero in every output, earning no reward.

What the guarantee needs (Corollary 1), carried by every observation (``GraphObs``):
  * ``u_base``: the base controller's action (``NetworkSystem.base_controller``), which makes the
    plant l_p-stable; the policy adds ``|M(w)| tanh(y)`` to it (scaled by the policy's ``kp``);
  * ``disturbance``: ``w_t = x_t - f_nom(x_{t-1}, u_{t-1})``, reconstructed with the system's
    *nominal* model (``NetworkSystem.nominal_model``), which may differ from the plant, in the
    coordinates of ``NetworkSystem.deviation`` (each agent's residual is local);
  * the error state (``NetworkSystem.error_state``), whose convergence to 0 is what stability means.

A third system costs one file: subclass ``NetworkSystem``, then name it ``module:CLASS`` or
``path/to/file.py:CLASS`` on any command line (or ``envs.registry.register`` it, or declare an entry
point of the group ``mad_gnn.systems``). The tutorial in ``docs/bring_your_own_system.md`` writes
one in under 80 lines.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@dataclasses.dataclass(frozen=True)
class SystemSpec:
    """The sizes the networks are built from (all static).

    ``action_dim``: m, the control input of one agent. ``obs_dim``: each agent's own observation
    (``GraphObs.agent_obs``). ``node_dim``/``edge_dim``: features of a graph node / edge.
    ``disturbance_dim``: n, the reconstructed disturbance of one agent. ``num_node_types``: node
    types are embedded (agents, goals, obstacles; buses). ``max_agents``/``num_nodes``: the padded
    sizes A and E. ``episode_length``: T steps per episode (the episode ends at a fixed t).
    """

    action_dim: int
    obs_dim: int
    node_dim: int
    edge_dim: int
    disturbance_dim: int
    num_node_types: int
    max_agents: int
    num_nodes: int
    episode_length: int

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"SystemSpec.{f.name} must be an int >= 1, got {v!r}")
        if self.num_nodes < self.max_agents:
            raise ValueError(
                f"SystemSpec.num_nodes ({self.num_nodes}) must be >= max_agents ({self.max_agents}): "
                "every agent is a node of the graph"
            )


@dataclasses.dataclass(frozen=True)
class ReferenceController:
    """A controller a system offers for comparison (``NetworkSystem.reference_controllers``), acting
    on the plant's state instead of a policy: a centralized LQR, a tuned per-agent law.

    ``act(ctrl, state, params) -> (max_agents, action_dim)`` is pure and zero in padded slots.
    ``ctrl`` is what ``setup(fitted, start_state, params)`` returns at an episode's reset (pure; the
    LQR gain of that episode's grid), from ``fitted``, what ``fit(key, params, num_agents)`` returned
    once on the host before any episode (parameters tuned on training scenarios; ``None`` without a
    ``fit``). ``description`` is the line ``mad-gnn evaluate --help`` lists it with.
    """

    description: str
    act: Callable[[Any, Any, Any], jax.Array]
    setup: Optional[Callable[[Any, Any, Any], Any]] = None
    fit: Optional[Callable[[jax.Array, Any, int], Any]] = None


@struct.dataclass
class Neighbours:
    """The communication graph as fixed-capacity neighbour lists: the sparse form of ``GraphObs.adj``
    and ``GraphObs.edges``, for graphs whose nodes have few neighbours (``envs.neighbours`` builds it).

    ``index[i, k]``: the k-th node that node i receives from (``-1`` where ``valid`` is false);
    ``edges[i, k]``: that edge's features; ``overflow[i]``: the senders of i that the K entries could
    not hold (dropped; a system reports it as a metric, ``envs.neighbours``)."""

    index: jax.Array  # (E, K) int32
    valid: jax.Array  # (E, K) bool
    edges: jax.Array  # (E, K, edge_dim)
    overflow: jax.Array  # (E,) int32


@struct.dataclass
class GraphObs:
    """What the policy sees of one environment (A agent slots, E graph nodes).

    Nodes are the communication graph's entities (agents, and whatever else the agents sense);
    ``agent_node[a]`` is the node of agent ``a``. ``adj[i, j]``: node i receives from node j (no
    self loops; only between active nodes). A message ``j -> i`` reads ``nodes[j] - frame[i]``:
    the sender in the receiver's frame (zeros where the system has no such symmetry), which makes
    the policy invariant to, e.g., a shift of the world or of every phase angle.

    The graph is given densely (``adj``, ``edges``), as neighbour lists (``neighbours``), or both.
    A system of many nodes gives the lists alone, with ``adj = edges = None``, so that nothing of
    its step costs ``E^2``; the scene-mode policy runs on either form (the ego mode needs the dense
    one).
    """

    agent_obs: jax.Array  # (A, obs_dim) each agent's own observation
    nodes: jax.Array  # (E, node_dim) node features, zero at inactive nodes
    node_type: jax.Array  # (E,) int32 in [0, num_node_types)
    node_mask: jax.Array  # (E,) bool, active nodes
    adj: Optional[jax.Array]  # (E, E) bool, G_c; None where only neighbours are given
    edges: Optional[jax.Array]  # (E, E, edge_dim) edge features, zero off the graph; None with adj
    frame: jax.Array  # (E, node_dim) the receiver frame of each node
    agent_node: jax.Array  # (A,) int32, node index of each agent slot
    agent_mask: jax.Array  # (A,) bool, active agents
    disturbance: jax.Array  # (A, disturbance_dim) w_t = x_t - f_nom(x_{t-1}, u_{t-1}); w_0 = x_0
    u_base: jax.Array  # (A, action_dim) the base controller's action at this state
    t: jax.Array  # () int32, steps taken in this episode
    # the same graph as neighbour lists; where given, the scene-mode graph networks run on them
    # (E K messages instead of E^2, mad_gnn.gnn) and read no adj or edges
    neighbours: Optional[Neighbours] = None

    @property
    def ego_nodes(self) -> jax.Array:
        """(A, E, node_dim): the graph in each agent's own frame (InforMARL's ego graph),
        ``nodes[j] - frame[agent_node[a]]``, zero at inactive nodes and for inactive agents."""
        mask = self.agent_mask[..., :, None, None] & self.node_mask[..., None, :, None]
        own = jnp.take_along_axis(self.frame, self.agent_node[..., :, None], axis=-2)  # (..., A, F)
        return jnp.where(mask, self.nodes[..., None, :, :] - own[..., :, None, :], 0.0)

    def agent_disturbance_nodes(self) -> jax.Array:
        """(E, disturbance_dim): the magnitude GNN's input ``W_t``, agents' nodes carry their
        ``w_t``, every other node zero. With neighbour lists (one environment, as the list path
        reads it) a scatter, ``O(A + E)``; on a dense graph, whose work is ``E^2`` anyway, a one-hot
        sum over any leading axes."""
        e = self.node_mask.shape[-1]
        w = jnp.where(self.agent_mask[..., None], self.disturbance, 0.0)
        if self.neighbours is None:
            at = self.agent_node[..., :, None] == jnp.arange(e)  # (..., A, E): agent a sits at node e
            return jnp.where(at[..., None], w[..., :, None, :], 0.0).sum(axis=-3)
        return jnp.zeros((e, w.shape[-1]), w.dtype).at[self.agent_node].add(w)

    def in_degree(self) -> jax.Array:
        """(E,) int32: the senders each node receives from, from ``adj`` or, without it, from the
        neighbour lists (their entries and what overflowed them)."""
        if self.adj is not None:
            return jnp.sum(self.adj, axis=-1, dtype=jnp.int32)
        nb = self.neighbours
        return jnp.sum(nb.valid, axis=-1, dtype=jnp.int32) + nb.overflow


class NetworkSystem:
    """A network system (paper, eq. 1) as pure functions of explicit state and parameters.

    Subclasses set ``name`` and ``params_class`` (a frozen ``flax.struct`` dataclass with int
    fields ``max_agents`` and ``episode_length``; shape-setting fields are ``pytree_node=False``)
    and implement the methods that raise ``NotImplementedError``. Every method is pure and
    jit/vmap-able; ``num_agents`` may be traced.
    """

    name: str = ""
    params_class: type = None
    # the episode metrics a learning curve draws beside the return; None: every one of them
    curve_metrics: Optional[tuple[str, ...]] = None

    def run_prefix(self) -> str:
        """How a run's default name starts (``<prefix><variant>_n<N>_s<seeds>``)."""
        return f"{self.name}_"

    # -- parameters ----------------------------------------------------------------------------
    def default_params(self, **overrides):
        return self.params_class(**overrides)

    def params_from_dict(self, d: dict):
        """Parameters from their JSON form (``config.json``); unknown fields are refused by name."""
        fields = {f.name for f in dataclasses.fields(self.params_class)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"{self.params_class.__name__}: unknown field(s) {unknown}")
        return self.params_class(**d)

    def with_max_agents(self, params, max_agents: int):
        """The same system padded to ``max_agents`` slots (evaluation at a larger N)."""
        return dataclasses.replace(params, max_agents=int(max_agents))

    def spec(self, params) -> SystemSpec:
        raise NotImplementedError

    # -- dynamics ------------------------------------------------------------------------------
    def reset(self, key: jax.Array, params, num_agents) -> tuple[GraphObs, Any]:
        """``obs, state``: an episode start of ``num_agents`` active agents."""
        raise NotImplementedError

    def step(self, key: jax.Array, state, action: jax.Array, params):
        """``obs, state, reward, done, info``: ``x_t = f(x_{t-1}, u_{t-1}) + w_t``.

        ``action (max_agents, action_dim)``; ``reward (max_agents,)`` each agent's own (zero in
        padded slots; the team reward is their sum); ``done ()``; ``info`` a pytree of per-step
        diagnostics that ``episode_metrics`` summarises."""
        raise NotImplementedError

    def nominal_model(self, state, action: jax.Array, params):
        """``f_nom(x, u)``: the noise-free next state under the *nominal* model, the one the
        disturbance is reconstructed with (``w_t = x_t - f_nom(x_{t-1}, u_{t-1})``)."""
        raise NotImplementedError

    def base_controller(self, state, params) -> jax.Array:
        """``u_base (max_agents, action_dim)``: the stabilizing base controller (Assumption 1)."""
        raise NotImplementedError

    def error_state(self, state, params) -> jax.Array:
        """``(max_agents, n)``: the error coordinates whose convergence to 0 Corollary 1 speaks of,
        zero in padded slots."""
        raise NotImplementedError

    def deviation(self, state, params) -> jax.Array:
        """``(max_agents, n)``: ``x - x*``, the state's deviation from the nominal equilibrium in the
        coordinates of ``GraphObs.disturbance``: ``w_0 = deviation(x_0)`` and ``w_t = deviation(x_t) -
        deviation(f_nom(x_{t-1}, u_{t-1}))``. The default, the error state, is right where the error
        state is that deviation itself (navigation's ``[p - g, v]``)."""
        return self.error_state(state, params)

    def episode_metrics(self, info, num_agents) -> dict:
        """Scalars of one episode from its ``info`` stacked over time (``(T, ...)``), e.g. the
        goal-reach rate; reported by training and evaluation beside the return."""
        return {}

    def draw_episode(self, states, params, num_agents: int, stem: str, title: str = "") -> list[str]:
        """Draw one recorded episode of ``num_agents`` agents (``states`` stacked over time, the reset
        first) into files ``<stem>.<ext>``; returns their paths (``mad-gnn gif``). The default
        animates the norm of each agent's error state (``envs.error_plot``); a system overrides it
        with its own picture."""
        from envs.error_plot import plot_errors

        errors = np.asarray(jax.vmap(lambda s: self.error_state(s, params))(states))
        return [plot_errors(errors, int(num_agents), f"{stem}.gif", title=title)]

    def episode_metric_names(self, params) -> tuple[str, ...]:
        """The names ``episode_metrics`` reports, from a traced reset and step (nothing runs)."""
        spec = self.spec(params)

        def one(key):
            _, state = self.reset(key, params, 1)
            info = self.step(key, state, jnp.zeros((spec.max_agents, spec.action_dim)), params)[4]
            return self.episode_metrics(jax.tree.map(lambda x: x[None], info), 1)

        return tuple(jax.eval_shape(one, jax.random.PRNGKey(0)))

    def nominal_scenario(self, params):
        """The same system with its plant equal to its model: every fault and model error of the
        scenario off (line trips, power steps, pushes, mismatched constants). The conformance check
        of Assumption 1 iterates the model of this scenario. The default: ``params`` as they are."""
        return params

    def reference_controllers(self) -> dict[str, ReferenceController]:
        """Controllers to compare a policy with, by name (``mad-gnn evaluate --controller NAME``),
        beside ``base``, the base controller alone, which every system has."""
        return {}

    # -- boundary checks -----------------------------------------------------------------------
    def check_num_agents(self, num_agents, params):
        """``num_agents`` as int32; a concrete value outside ``[1, max_agents]`` is refused
        (``envs.system.check_num_agents``, for a system's module-level functions)."""
        return check_num_agents(num_agents, params.max_agents)


def is_concrete(x) -> bool:
    """True when ``x`` has a value now (not a tracer inside jit/vmap)."""
    try:
        np.asarray(x)
        return True
    except Exception:  # noqa: BLE001 - tracers raise several error types
        return False


def check_num_agents(num_agents, max_agents: int):
    """``num_agents`` as int32; a concrete value outside ``[1, max_agents]`` is refused."""
    if is_concrete(num_agents):
        n = np.asarray(num_agents)
        if n.ndim != 0 or not np.issubdtype(n.dtype, np.integer):
            raise ValueError(f"num_agents must be an integer scalar, got {num_agents!r}")
        if not 1 <= int(n) <= max_agents:
            raise ValueError(f"num_agents must be in [1, max_agents={max_agents}], got {int(n)}")
    # a traced value cannot be checked here; it is clipped into [1, max_agents]
    return jnp.clip(jnp.asarray(num_agents, jnp.int32), 1, max_agents)


def need(obj, cond, name: str, what: str) -> None:
    """Refuse a bad field of a configuration ``obj`` by name unless ``cond``: raises
    ``ValueError("<Class>.<name> <what>, got <value>")``. The one validator of the systems'
    parameters and of ``mad_gnn``'s configurations."""
    if not cond:
        raise ValueError(f"{type(obj).__name__}.{name} {what}, got {getattr(obj, name)!r}")


def check_field(params, name: str, ok, what: str) -> None:
    """Refuse a bad parameter by name (``need``). ``ok`` is called on the value only when it is
    concrete (a traced field, inside a vmapped sweep, is checked where it was made)."""
    v = getattr(params, name)
    if v is None or not all(is_concrete(x) for x in jax.tree.leaves(v)):
        return
    need(params, ok(v), name, what)


def safe_sqrt(sq: jax.Array) -> jax.Array:
    """``sqrt`` of a squared norm ``sq >= 0`` with a zero (not NaN) gradient at 0."""
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def check_system(system) -> None:
    """Refuse an object that does not implement the protocol, naming what it lacks."""
    if not isinstance(system, NetworkSystem):
        missing = [
            m
            for m in ("spec", "reset", "step", "nominal_model", "base_controller", "error_state")
            if not callable(getattr(system, m, None))
        ]
        if missing:
            raise TypeError(
                f"{type(system).__name__} does not implement the network-system protocol "
                f"(envs.system.NetworkSystem): missing {missing}"
            )
    if getattr(system, "params_class", None) is None:
        raise TypeError(f"{type(system).__name__}.params_class is not set")
    for m in ("spec", "reset", "step", "nominal_model", "base_controller", "error_state"):
        impl = getattr(type(system), m, None)
        if impl is getattr(NetworkSystem, m):
            raise TypeError(f"{type(system).__name__} does not implement NetworkSystem.{m}")
