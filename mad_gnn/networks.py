"""The networks of the MAD-GNN policy: direction, magnitude and critics (Flax modules).

Paper, Methodology, eqs. ``policy_param``--``direction_output``. ``mad_gnn.policy`` assembles them
into the policy and its log-probabilities; this module only computes.

Every network step is split into a *non-recurrent* part and a *recurrent* part, so that a whole
stored sequence can run its graph networks on every step at once and scan over time only where
there is memory (the GRU of the direction, the LRU of the magnitude):

    enc_t   = Actor.encode(obs_t)            graph networks, MLPs, base controller   (batched over t)
    carry_t = Actor.recur(carry_{t-1}, enc_t) GRU cell and LRU state update            (lax.scan over t)
    out_t   = Actor.heads(enc_t, carry_t)    Gaussian mean, LRU readout, SSM, ||.||  (batched over t)

``Actor.__call__`` is exactly ``heads(enc, recur(carry, enc))`` with ``enc = encode(obs)``, so a
rollout (one step at a time) and a re-evaluation (whole sequences) run the same operations.

Graph modes (``PolicyConfig.graph``) of the direction and critic GNNs:
  * ``"scene"`` (default): one message-passing pass over the environment's communication graph
    (``envs.system.GraphObs``: e.g. agents, goals and obstacles in navigation, buses in the power
    grid). Agent i aggregates the messages of its neighbours, i.e. its local graph ``G_c^[i]``; a
    message ``j -> i`` carries ``x_j`` in the receiver's frame (``nodes[j] - frame[i]``), the
    edge features and ``j``'s node-type embedding. Agent i's direction reads its own node
    (``agent_node[i]``); the critic combines that node with the mean over the scene.
  * ``"ego"``: InforMARL's per-agent ego graph: every agent runs the whole GNN on its own copy of
    the graph in its own frame and reads its own node (A times the work of ``"scene"``).

The networks are sized from the system's ``envs.system.SystemSpec`` (action, node, edge and
disturbance sizes, node types); nothing here knows a particular system.

The magnitude GNN is ego-independent in both modes: it runs once per environment on the
disturbance graph and each agent reads its own node.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from envs.system import SystemSpec, safe_sqrt
from mad_gnn.gnn import DirectionGNN, LayerNorm, MagnitudeGNN, ego_readout, magnitude_gnn_gain_bound, masked_mean
from mad_gnn.lru import StableSSM, ssm_hinf_gain_bound

GRAPH_MODES = ("scene", "ego")


# --------------------------------------------------------------------------------------------
# what the networks produce


@struct.dataclass
class PolicyCarry:
    """Recurrent controller state ``s_t = (xi_t, h_t)`` (paper, after eq. ``direction_output``), and
    the magnitude's internal model of constant disturbances.

    ``lru``: LRU state xi, complex64, ``(*batch, A, lru_states)`` (``(*batch, A, 0)``-sized without a
    magnitude; ``(*batch, lru_states)`` for a team's magnitude, one SSM for the team).
    ``gru``: GRU state h, ``(*batch, A, gru_hidden)`` (``(*batch, gru_hidden)`` for a team's
    direction). ``washout``: ``d_t``, the estimate of the constant part of the LRU's input
    (``Actor.washout``; zero-sized when it is off).
    """

    lru: jax.Array
    gru: jax.Array
    washout: jax.Array


@struct.dataclass
class Encoding:
    """The non-recurrent part of one actor step (per environment).

    ``direction_features``: the GRU input (A, actor_mlp[-1]) (``(actor_mlp[-1],)`` for a team's
    direction); ``lru_input``: the LRU input z_t = Phi(W_t) (A, z) (the team's disturbances for a
    team's magnitude; an empty (A, 0) array without a magnitude); ``u_base``: K_p times the
    system's base controller, (A, m) (zeros without one).
    """

    direction_features: jax.Array
    lru_input: jax.Array
    u_base: jax.Array


@struct.dataclass
class StepOutput:
    """Everything the actor computes at one step, before sampling (per agent)."""

    mean: jax.Array  # (A, m) mu
    log_std: jax.Array  # (m,) state-independent log sigma
    magnitude: jax.Array  # (A,) M_t = min(||SSM||, m_max)  (ones without a magnitude)
    u_base: jax.Array  # (A, m) K_p u_base(x)          (zeros without a base controller)


# --------------------------------------------------------------------------------------------
# building blocks


class MLP(nn.Module):
    """ReLU MLP. ``layer_norm``: the MAPPO/InforMARL form, LayerNorm on the input and after each
    activated layer (the original implementation's MLPs), which keeps a randomly initialised
    network's larger inputs, e.g. GNN embeddings, from swamping a small input like t / T
    (docs/design_choices.md, "Critic")."""

    features: Sequence[int]
    activate_last: bool = True
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        if self.layer_norm:
            x = LayerNorm(name="norm_in")(x)
        for i, f in enumerate(self.features):
            x = nn.Dense(f)(x)
            if i < len(self.features) - 1 or self.activate_last:
                x = nn.relu(x)
                if self.layer_norm:
                    x = LayerNorm(name=f"norm_{i}")(x)
        return x


def direction_gnn(cfg, spec: SystemSpec, name=None) -> DirectionGNN:
    return DirectionGNN(
        hidden=cfg.gnn_hidden,
        heads=cfg.gnn_heads,
        num_attention_layers=cfg.gnn_attention_layers,
        msg_hidden=cfg.msg_hidden,
        msg_hidden_layers=cfg.msg_hidden_layers,
        num_types=spec.num_node_types,
        embed_dim=cfg.embed_dim,
        edge_dim=spec.edge_dim,
        name=name,
    )


def stable_ssm(cfg, out_dim: int, name=None) -> StableSSM:
    return StableSSM(
        state_dim=cfg.lru_states,
        lru_out=cfg.lru_out,
        hidden=cfg.ssm_hidden,
        out_dim=out_dim,
        r_min=cfg.lru_r_min,
        r_max=cfg.lru_r_max,
        max_phase=cfg.lru_max_phase,
        out_scale=cfg.mag_init_scale,
        name=name,
    )


def graph_embeddings(gnn: DirectionGNN, graph: str, obs) -> jax.Array:
    """Node embeddings of the direction/critic GNN: ``(E, H)`` for ``"scene"`` (on ``obs.neighbours``
    where the system gives them, else on the dense ``adj``), ``(A, E, H)`` for ``"ego"`` (one ego
    graph per agent, ``obs.ego_nodes``, dense)."""
    if graph == "scene":
        if obs.neighbours is not None:  # the neighbour-list path: E K messages (mad_gnn.gnn)
            return list_embeddings(gnn, obs)
        return gnn(obs.nodes, obs.node_type, obs.edges, obs.adj, obs.node_mask, offset=obs.frame)
    return ego_embeddings(gnn, obs)


def list_embeddings(gnn: DirectionGNN, obs, rows=None) -> jax.Array:
    """The scene embeddings on ``obs.neighbours``: ``(E, H)``, or ``(R, H)`` at the nodes ``rows``."""
    nb = obs.neighbours
    return gnn.neighbours(obs.nodes, obs.node_type, nb.edges, nb.index, nb.valid, obs.node_mask, obs.frame, rows)


def agent_embeddings(gnn: DirectionGNN, graph: str, obs) -> jax.Array:
    """``(A, H)``: each agent's embedding, its node of the scene graph or of its own ego graph. On
    neighbour lists the last layer runs at the agents' nodes alone."""
    if graph == "scene" and obs.neighbours is not None:
        return list_embeddings(gnn, obs, rows=obs.agent_node)
    return agent_readout(graph_embeddings(gnn, graph, obs), graph, obs)


def ego_embeddings(gnn: DirectionGNN, obs) -> jax.Array:
    """``(A, E, H)``: one dense ego graph per agent (``obs.ego_nodes``)."""
    if obs.adj is None:
        raise ValueError(
            "policy.graph 'ego' builds one dense graph per agent and needs GraphObs.adj, which this "
            "observation leaves out (neighbour lists alone); use policy.graph 'scene', or the "
            "system's dense graph (navigation: env.neighbour_capacity 0)"
        )
    return gnn(obs.ego_nodes, obs.node_type, obs.edges, obs.adj, obs.node_mask)


def agent_nodes(h: jax.Array, obs) -> jax.Array:
    """``(A, H)``: the rows of the scene embeddings ``h (E, H)`` at the agents' nodes."""
    return jnp.take(h, obs.agent_node, axis=-2)


def agent_readout(h: jax.Array, graph: str, obs) -> jax.Array:
    """Agent i's embedding ``(A, H)``: its node of the scene graph, or its node of its own ego graph."""
    return agent_nodes(h, obs) if graph == "scene" else ego_readout(h, obs.agent_node)


def safe_norm(s):
    """``||s||_2`` over the last axis with a zero (not NaN) gradient at ``s = 0``; ``|s|`` for one entry."""
    if s.shape[-1] == 1:
        return jnp.abs(s[..., 0])
    return safe_sqrt(jnp.sum(s * s, axis=-1))


# --------------------------------------------------------------------------------------------
# direction psi(x_{t:0}) = Head(GRU(MLP(GNN(X_t))))   (eq. direction_output)


class GNNDirection(nn.Module):
    """Direction: GNN -> readout (+ own observation) -> MLP -> GRU -> Gaussian mean head."""

    cfg: Any
    spec: SystemSpec

    def setup(self):
        cfg, m = self.cfg, self.spec.action_dim
        self.gnn = direction_gnn(cfg, self.spec)
        self.mlp = MLP(cfg.actor_mlp, layer_norm=cfg.actor_layer_norm)
        self.gru = nn.GRUCell(cfg.gru_hidden)
        self.mean = nn.Dense(
            m, kernel_init=nn.initializers.orthogonal(cfg.mean_init_gain), bias_init=nn.initializers.zeros
        )
        self.log_std = self.param("log_std", nn.initializers.constant(cfg.log_std_init), (m,))

    def encode(self, obs):
        v = agent_embeddings(self.gnn, self.cfg.graph, obs)
        if self.cfg.concat_agent_obs:
            v = jnp.concatenate([v, obs.agent_obs], axis=-1)
        return self.mlp(v)

    def recur(self, h, x):
        return self.gru(h, x)[0]

    def head(self, h):
        """The raw Gaussian mean (the distribution bounds it, ``bound_mean``) and ``log sigma``."""
        return self.mean(h), self.log_std


class CentralizedDirection(nn.Module):
    """Ablation 2 direction: MLP on the concatenated observations of all N agents -> GRU -> head."""

    cfg: Any
    spec: SystemSpec
    num_agents: int

    def setup(self):
        cfg, m = self.cfg, self.spec.action_dim
        self.mlp = MLP(cfg.actor_mlp, layer_norm=cfg.actor_layer_norm)
        self.gru = nn.GRUCell(cfg.gru_hidden)
        self.mean = nn.Dense(
            self.num_agents * m,
            kernel_init=nn.initializers.orthogonal(cfg.mean_init_gain),
            bias_init=nn.initializers.zeros,
        )
        self.log_std = self.param("log_std", nn.initializers.constant(cfg.log_std_init), (m,))

    def encode(self, obs):
        return self.mlp(obs.agent_obs.reshape(-1))

    def recur(self, h, x):
        return self.gru(h, x)[0]

    def head(self, h):
        return self.mean(h).reshape(self.num_agents, self.spec.action_dim), self.log_std


# --------------------------------------------------------------------------------------------
# magnitude M(w) = min(||SSM(Phi(w))||, m_max)   (Corollary 1's operator)


# frequencies of the LRU's H-infinity bound inside the policy (a prescribed gain recomputes it at every
# call: 6 ms forward, 19 ms with its gradient at 128 on the 2-core EPYC, against 31 and 83 ms at 512,
# for a bound 40% above the LRU's norm instead of 8%); reported bounds use ``REPORT_GRID``
PRESCRIBED_GRID = 128
REPORT_GRID = 512


def prescribed_scale(cfg, raw_bound):
    """``gamma / gamma_raw(theta)``: the factor that gives the magnitude the prescribed gain
    ``PolicyConfig.magnitude_gain`` (1 when none is prescribed)."""
    if cfg.magnitude_gain > 0:
        return cfg.magnitude_gain / raw_bound
    return jnp.ones((), jnp.float32)


def prescribed(magnitude, s):
    """A magnitude part's SSM output ``s`` scaled to its prescribed gain (``s`` itself without one)."""
    cfg = magnitude.cfg
    if cfg.magnitude_gain <= 0:
        return s
    raw = magnitude.raw_gain_bound(magnitude.variables["params"], cfg, None, PRESCRIBED_GRID)
    return s * prescribed_scale(cfg, raw)


def magnitude_gain_bound(raw_gain_bound, params, cfg, max_degree):
    """Upper bound on the l2 gain of a magnitude part whose bound before scaling is ``raw_gain_bound``:
    the prescribed gain, or that bound (on ``REPORT_GRID`` frequencies)."""
    if cfg.magnitude_gain > 0:
        raw = raw_gain_bound(params, cfg, max_degree, PRESCRIBED_GRID)
        return raw * prescribed_scale(cfg, raw)
    return raw_gain_bound(params, cfg, max_degree)


class GNNMagnitude(nn.Module):
    """Unsaturated magnitude ``SSM(z_{t:0})``, ``z_t = Phi(W_t)``.

    The disturbance graph does not depend on the ego, so ``Phi`` runs once per environment and
    each agent reads its own node; the SSM then runs node-wise (shared parameters).

    With a prescribed gain ``gamma`` (``PolicyConfig.magnitude_gain > 0``), ``Phi``'s values are
    degree-normalized (its gain bound then holds on every graph) and the output is
    ``gamma / (gamma(SSM) gamma(Phi)) SSM(z)``, both bounds computed from the parameters at every
    call: its l2 gain is at most ``gamma`` for every parameter value and every graph.
    """

    cfg: Any

    def setup(self):
        cfg = self.cfg
        self.gnn = MagnitudeGNN(
            cfg.mag_gnn_features, cfg.mag_gnn_heads, cfg.mag_self_loops, degree_normalized=cfg.magnitude_gain > 0
        )
        self.ssm = stable_ssm(cfg, cfg.mag_out_dim)

    def encode(self, obs):
        w = obs.agent_disturbance_nodes()
        nb = obs.neighbours
        if nb is not None:  # the neighbour-list path
            return self.gnn.neighbours(w, nb.index, nb.valid, obs.node_mask, rows=obs.agent_node)
        return agent_nodes(self.gnn(w, obs.adj, obs.node_mask), obs)  # (A, z)

    def recur(self, xi, z):
        return self.ssm.state_update(xi, z)

    def head(self, xi, z):
        return prescribed(self, self.ssm.readout(xi, z))  # (A, mag_out_dim)

    @staticmethod
    def raw_gain_bound(params, cfg, max_degree, grid: int = REPORT_GRID):
        """``gamma(SSM) gamma(Phi)`` (Corollary 1) before any prescribed scale; ``Phi``'s over graphs whose
        nodes have degree <= ``max_degree`` (any graph when ``Phi`` is degree-normalized)."""
        return ssm_hinf_gain_bound(params["ssm"], grid) * magnitude_gnn_gain_bound(
            params["gnn"], max_degree, cfg.mag_self_loops, cfg.mag_gnn_heads, degree_normalized=cfg.magnitude_gain > 0
        )

    @staticmethod
    def gain_bound(params, cfg, max_degree):
        """Upper bound on the l2 gain of ``head(encode(.))`` over graphs of degree <= ``max_degree``."""
        return magnitude_gain_bound(GNNMagnitude.raw_gain_bound, params, cfg, max_degree)


class CentralizedMagnitude(nn.Module):
    """Ablation 2 magnitude: the SSM on the concatenated disturbances of all N agents (no GNN); with a
    prescribed gain, scaled as ``GNNMagnitude``'s."""

    cfg: Any
    num_agents: int

    def setup(self):
        self.ssm = stable_ssm(self.cfg, self.num_agents * self.cfg.mag_out_dim)

    def encode(self, obs):
        return obs.disturbance.reshape(-1)

    def recur(self, xi, z):
        return self.ssm.state_update(xi, z)

    def head(self, xi, z):
        return prescribed(self, self.ssm.readout(xi, z)).reshape(self.num_agents, self.cfg.mag_out_dim)

    @staticmethod
    def raw_gain_bound(params, cfg, max_degree, grid: int = REPORT_GRID):
        """``gamma(SSM)``: there is no graph network (``max_degree`` is unused)."""
        return ssm_hinf_gain_bound(params["ssm"], grid)

    @staticmethod
    def gain_bound(params, cfg, max_degree):
        return magnitude_gain_bound(CentralizedMagnitude.raw_gain_bound, params, cfg, max_degree)


# --------------------------------------------------------------------------------------------
# the actor


class Actor(nn.Module):
    """One step of the policy for one environment, in three parts (see the module docstring),
    composed of a direction, a magnitude (or none) and the action distribution.

    ``direction``: ``encode(obs) -> features``, ``recur(h, features) -> h``, ``head(h) -> (raw mean,
    log sigma)``; ``magnitude`` (``None``: the action has no magnitude and no base controller):
    ``encode(obs) -> z``, ``recur(xi, z) -> xi``, ``head(xi, z) -> s``, with ``M = min(||s||,
    m_max)``; ``distribution``: ``bound_mean(raw)`` (``mad_gnn.distributions``). ``team_size``: the
    one team size the parts run at (a direction or magnitude on the concatenated team), else ``None``.

    ``washout``: the rate ``alpha`` of the magnitude's internal model of constant disturbances.
    The LRU reads ``y_t = z_t - d_t`` instead of ``z_t = Phi(W_t)``, where ``d_t = (1 - alpha)
    d_{t-1} + alpha z_t`` tracks the constant part of ``z``: ``y = (1 - alpha)(1 - q^-1) / (1 -
    (1 - alpha) q^-1) z``, a stable high-pass filter of gain ``2 (1 - alpha) / (2 - alpha) < 1``, so
    the magnitude's gain bound (Corollary 1) holds as it is, and a residual that settles to a
    constant (a model error at the plant's new equilibrium, a sustained step) leaves ``y``, and so
    ``M``, geometrically. 0: off (``y = z``).
    """

    direction: nn.Module
    magnitude: Optional[nn.Module]
    distribution: Any
    action_dim: int
    m_max: float = 2.0
    kp: float = 1.0
    learn_kp: bool = False
    team_size: Optional[int] = None
    washout: float = 0.0

    def setup(self):
        if self.magnitude is not None and self.learn_kp:
            self.log_kp = self.param("log_kp", nn.initializers.constant(math.log(self.kp)), ())

    def _check(self, obs):
        a = obs.agent_obs.shape[-2]
        if self.team_size is not None and a != self.team_size:
            raise ValueError(
                f"this centralized actor was built for N={self.team_size} agents (its input is the concatenation "
                f"of {self.team_size} agents' observations) and cannot run with {a} agents; use a GNN variant "
                "to change the number of agents"
            )

    def gain(self):
        """``K_p``, the policy's gain on the system's base controller."""
        if self.learn_kp:
            return jnp.exp(self.log_kp)
        return jnp.asarray(self.kp, jnp.float32)

    def encode(self, obs) -> Encoding:
        self._check(obs)
        x = self.direction.encode(obs)
        if self.magnitude is None:
            a = obs.agent_obs.shape[-2]
            return Encoding(
                direction_features=x, lru_input=jnp.zeros((a, 0), x.dtype), u_base=jnp.zeros((a, self.action_dim))
            )
        return Encoding(direction_features=x, lru_input=self.magnitude.encode(obs), u_base=self.gain() * obs.u_base)

    def washed(self, z, d):
        """The LRU's input: ``z - d`` with the internal model on, else ``z``."""
        return z - d if self.washout > 0 else z

    def recur(self, carry: PolicyCarry, enc: Encoding) -> PolicyCarry:
        gru = self.direction.recur(carry.gru, enc.direction_features)
        if self.magnitude is None:
            return PolicyCarry(lru=carry.lru, gru=gru, washout=carry.washout)
        d = carry.washout
        if self.washout > 0:
            d = (1.0 - self.washout) * d + self.washout * enc.lru_input
        lru = self.magnitude.recur(carry.lru, self.washed(enc.lru_input, d))
        return PolicyCarry(lru=lru, gru=gru, washout=d)

    def heads(self, enc: Encoding, carry: PolicyCarry) -> StepOutput:
        raw, log_std = self.direction.head(carry.gru)
        mean = self.distribution.bound_mean(raw)
        if self.magnitude is None:
            magnitude = jnp.ones(mean.shape[:-1], mean.dtype)
        else:
            s = self.magnitude.head(carry.lru, self.washed(enc.lru_input, carry.washout))
            magnitude = jnp.minimum(safe_norm(s), self.m_max)
        return StepOutput(mean=mean, log_std=log_std, magnitude=magnitude, u_base=enc.u_base)

    def __call__(self, carry: PolicyCarry, obs):
        enc = self.encode(obs)
        carry = self.recur(carry, enc)
        return carry, self.heads(enc, carry)

    def magnitude_unsaturated(self, xi, obs):
        """``SSM(z_{t:0})`` before the norm and the ``m_max`` saturation (without the washout, whose gain
        is below 1): ``(xi, s (A, mag_out_dim))``."""
        self._check(obs)
        z = self.magnitude.encode(obs)
        xi = self.magnitude.recur(xi, z)
        return xi, self.magnitude.head(xi, z)


# --------------------------------------------------------------------------------------------
# critics


class GNNCritic(nn.Module):
    """Default critic: the direction-GNN architecture with its own parameters, then an MLP -> value (A,).

    ``"scene"``: ``[mean over the scene's active nodes, node i]``, so each agent gets its own value
    from one graph pass. ``"ego"``: the mean over agent i's ego graph (InforMARL).
    """

    cfg: Any
    spec: SystemSpec

    @nn.compact
    def __call__(self, obs):
        cfg = self.cfg
        h = graph_embeddings(direction_gnn(cfg, self.spec, "gnn"), cfg.graph, obs)
        pooled = masked_mean(h, obs.node_mask)  # (H,) scene, (A, H) ego
        if cfg.graph == "scene":
            own = agent_nodes(h, obs)
            pooled = jnp.concatenate([jnp.broadcast_to(pooled[..., None, :], own.shape), own], axis=-1)
        x = with_time(pooled, obs, cfg, self.spec.episode_length)
        v = nn.Dense(1, name="value")(MLP(cfg.critic_mlp, layer_norm=cfg.critic_layer_norm, name="mlp")(x))
        return jnp.where(obs.agent_mask, v[..., 0], 0.0)


def with_time(x, obs, cfg, episode_length):
    """``[x, t / T]`` per row when ``cfg.critic_time`` (else ``x``)."""
    if not cfg.critic_time:
        return x
    t = jnp.broadcast_to(obs.t.astype(x.dtype) / episode_length, x.shape[:-1] + (1,))
    return jnp.concatenate([x, t], axis=-1)


class MLPCritic(nn.Module):
    """Ablation 3 critic: MLP on the concatenated observations of all N agents -> ``(A,)`` values."""

    cfg: Any
    spec: SystemSpec
    num_agents: int

    @nn.compact
    def __call__(self, obs):
        a = obs.agent_obs.shape[-2]
        if a != self.num_agents:
            raise ValueError(
                f"variant 'mlp_critic' has a centralized critic built for N={self.num_agents} agents and cannot "
                f"evaluate {a} agents (the actor itself runs at any N)"
            )
        x = with_time(obs.agent_obs.reshape(-1), obs, self.cfg, self.spec.episode_length)
        v = nn.Dense(a, name="value")(MLP(self.cfg.critic_mlp, layer_norm=self.cfg.critic_layer_norm, name="mlp")(x))
        return jnp.where(obs.agent_mask, v, 0.0)
