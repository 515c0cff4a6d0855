"""The stabilizing GNN magnitude-and-direction (MAD) policy: assembly, sampling, log-probabilities.

The networks themselves (direction, magnitude, critics) are in ``mad_gnn.networks``; this module
turns them into the pure functions of ``Policy`` and owns the change-of-variables log-probability.

Paper: "Distributed Control of Network Systems in the Space of Stabilizing Graph Neural Network
Policies", Methodology, eqs. ``policy_param``--``direction_output``, Corollary 1 and
"Practical Implementation with PPO". For every agent i (all functions are per environment; vmap
over environments and, where needed, time):

    u_t     = u_base,t + |M_t(w_{t:0})| * D_t,            D_t = tanh(y_t),  y_t ~ N(mu_t, diag sigma^2)
    u_base  = K_p u_base(x)                                (the system's base controller, pre-stabilises the plant)
    M_t     = min(||SSM(z_{t:0})||_2, m_max), z_t = Phi(W_t) (magnitude: stable SSM on the disturbance GNN;
                                           the SSM has ``mag_out_dim`` outputs per agent, 1 = the paper's |.|)
    SSM(z)  = NN(LRU(z)) + F z                             (``mad_gnn.lru.StableSSM``)
    (mu_t, sigma) = psi(x_{t:0}) = Head(GRU(MLP(GNN(X_t)))) (direction, eq. ``direction_output``)

By Corollary 1, with ``|D_t| <= 1`` (componentwise) and the finite gains of ``Phi`` (``mad_gnn.gnn``)
and of the SSM (``mad_gnn.lru``), ``||u - u_base|| <= sqrt(m) gamma(SSM) gamma(Phi) ||w||`` (m the action
size: ``||D_t||_2 <= sqrt(m)``)
(``Policy.magnitude_gain_bound``) for *every* parameter value, so the closed loop stays in l_p
whatever the direction network does. No floor is added to the magnitude: ``u - u_base`` is exactly
zero when the disturbance history is zero (epsilon appears only inside ``log(M + eps)``).
``PolicyConfig.magnitude_gain = gamma`` prescribes the gain instead (``gamma(SSM) gamma(Phi) = gamma``
by construction), the number ``mad_gnn.small_gain`` certifies a plant's model error against.

Log-probability (PPO section): by change of variables through ``u = u_base + M tanh(y)``
(``mad_gnn.distributions``); re-evaluation reconstructs the stored direction under the new
magnitude, so at identical parameters the PPO ratio is 1 up to float32 rounding.

Variants (``PolicyConfig.variant``) are factories of the policy's parts (``mad_gnn.variants``): a
direction, a magnitude (or none), a critic and an action distribution (``mad_gnn.distributions``,
which owns sampling, the change-of-variables log-probability and the entropies). ``make_policy``
assembles the parts and knows no variant by its name.

Recurrent state (``PolicyCarry``): per-agent LRU state (complex64) and GRU state, zero at episode
start. ``act`` resets the carry itself wherever ``obs.t == 0``; ``evaluate_sequence`` runs the
graph networks on every stored step at once and scans only the GRU and LRU state updates over
time (exact BPTT), resetting at ``resets`` (default ``obs.t == 0``).

Graph mode (``PolicyConfig.graph``, see ``mad_gnn.networks``): ``"scene"`` (default) runs one
message-passing pass per environment, agent i reading node i of the communication graph;
``"ego"`` is InforMARL's per-agent ego graph.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional, Sequence

import jax
import jax.numpy as jnp

from envs.system import GraphObs, SystemSpec, need
from mad_gnn import variants
from mad_gnn.distributions import ENTROPIES, ActionRecord, check_entropy_kind, gaussian_entropy
from mad_gnn.networks import GRAPH_MODES, Actor, Encoding, PolicyCarry, StepOutput
from mad_gnn.variants import PolicyParts, policy_parts
from mad_gnn.xla import check_cpu_scheduler

__all__ = [
    "VARIANTS",
    "GRAPH_MODES",
    "ENTROPIES",
    "PolicyConfig",
    "Policy",
    "PolicyCarry",
    "StepOutput",
    "Encoding",
    "ActionRecord",
    "PolicyParts",
    "make_policy",
    "NO_STABILITY_ACTIONS",
    "parameter_counts",
    "dummy_observation",
]

VARIANTS = tuple(variants.VARIANTS)
NO_STABILITY_ACTIONS = ("gaussian", "tanh")


# --------------------------------------------------------------------------------------------
# configuration


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Every size and constant of the policy. Frozen and hashable (safe as a jit static arg).

    Defaults follow the paper / InforMARL, except those docs/design_choices.md lists. ``learn_kp``
    makes the base-controller gain learnable as ``K_p = exp(log_kp)`` (initialised at ``kp``), which
    keeps it positive, so the base controller stays a proportional attraction to the goal; ``K_p``
    is shared by all agents.
    ``num_agents`` is the training N of the centralized parts (``centralized_actor``'s actor,
    ``mlp_critic``'s critic); ``None`` takes the system's ``max_agents`` in ``make_policy``.
    """

    variant: str = "mad_gnn"
    # direction / critic GNN (InforMARL): "scene" runs one message-passing pass per environment,
    # "ego" one per agent on its own ego graph (InforMARL's form; A times the work)
    graph: str = "scene"
    gnn_hidden: int = 16
    gnn_heads: int = 3
    gnn_attention_layers: int = 2
    msg_hidden: int = 16
    msg_hidden_layers: int = 1
    embed_dim: int = 2
    concat_agent_obs: bool = True  # InforMARL feeds [GNN readout, own observation] to the actor MLP
    # direction head
    actor_mlp: Sequence[int] = (64, 64)
    gru_hidden: int = 64
    mean_init_gain: float = 0.01
    log_std_init: float = 0.0
    # LayerNorm on the direction MLP's input and after each hidden layer (the original's MLPs); off
    # (docs/design_choices.md, "Other settings kept at their values")
    actor_layer_norm: bool = False
    # magnitude
    mag_gnn_features: Sequence[int] = (16, 16)
    mag_gnn_heads: int = 1
    mag_self_loops: bool = True
    lru_states: int = 64
    lru_out: int = 64
    ssm_hidden: int = 64
    lru_r_min: float = 0.85
    lru_r_max: float = 0.9
    lru_max_phase: float = 2 * math.pi
    m_max: float = 2.0
    # the rate of the magnitude's internal model of constant disturbances (networks.Actor.washout): the
    # LRU reads its input less the input's tracked constant part; 0: off
    washout: float = 0.0
    # a prescribed l2 gain gamma of w -> M (networks.GNNMagnitude): the output scaled by gamma over the
    # operator's gain bound, recomputed from the parameters at every call; 0: none
    # (docs/robustness.md, "A magnitude of prescribed gain")
    magnitude_gain: float = 0.0
    # the initial magnitude's scale (the SSM's output layers' init std, relative to LeCun's); M at
    # initialisation is exactly proportional to it (mad_gnn.lru.StableSSM.out_scale); 1 is LeCun's
    # (docs/design_choices.md, "Initial magnitude")
    mag_init_scale: float = 3.0
    # SSM outputs per agent, M = min(||s||_2, m_max); 1 is |s|. A vector's norm is rarely near zero,
    # where log M (the PPO ratio's -m log M) is ill-conditioned (docs/design_choices.md,
    # "Conditioning the magnitude for PPO")
    mag_out_dim: int = 16
    # base controller
    # K_p, the gain on the system's base controller; 1.0 is the original's (docs/design_choices.md,
    # "Base-controller gain")
    kp: float = 1.0
    learn_kp: bool = False
    # numerics
    eps: float = 1e-6  # only inside log(M + eps)
    # re-evaluated directions are clipped to +-(1 - direction_clip) before atanh; 1e-3 bounds |y| by
    # 3.8 and keeps an action that leaves the new support from dominating the ratio (the original
    # clamps at 0.999 too; docs/design_choices.md, "Conditioning the magnitude for PPO")
    direction_clip: float = 1e-3
    # bound the Gaussian mean of a squashed direction at atanh(1 - direction_clip) (3.8), the largest
    # y the clip resolves, so that it cannot drift deep into a saturated tail, where the PPO ratios
    # overflow (mad_gnn.distributions.TanhGaussianAction.bound_mean; docs/design_choices.md,
    # "Bounded Gaussian mean")
    bound_mean: bool = True
    # the no_stability action: "gaussian" samples u = y unbounded, as the original implementation's
    # code (and its InforMARL curves); "tanh" is u = tanh(y), the paper's reading of "M_t = 1" (the
    # MAD policy with u_base = 0 and M = 1). Only variant "no_stability" reads it.
    no_stability_action: str = "gaussian"
    # critic
    critic_mlp: Sequence[int] = (64, 64)
    # the critic also reads t / episode_length: an episode ends at a fixed t (a terminal step), so
    # the value depends on the time left, which a memoryless critic cannot otherwise see (the
    # original's critic is recurrent; docs/design_choices.md, "Critic")
    critic_time: bool = True
    # LayerNorm on the critic MLP's input and after each hidden layer (the original's MLPs), so that
    # the GNN embeddings do not swamp t / T (TrainConfig.critic_lr; docs/design_choices.md, "Critic")
    critic_layer_norm: bool = True
    # centralized parts
    num_agents: Optional[int] = None

    def __post_init__(self):
        # tuples, so that the config stays hashable when lists are passed
        for name in ("actor_mlp", "mag_gnn_features", "critic_mlp"):
            object.__setattr__(self, name, tuple(getattr(self, name)))

        need(self, self.variant in VARIANTS, "variant", f"must be one of {VARIANTS}")
        need(self, self.graph in GRAPH_MODES, "graph", f"must be one of {GRAPH_MODES}")
        for name in (
            "gnn_hidden",
            "gnn_heads",
            "msg_hidden",
            "embed_dim",
            "gru_hidden",
            "mag_gnn_heads",
            "lru_states",
            "lru_out",
            "ssm_hidden",
            "mag_out_dim",
        ):
            v = getattr(self, name)
            need(self, isinstance(v, int) and v >= 1, name, "must be a positive int")
        for name in ("gnn_attention_layers", "msg_hidden_layers"):
            v = getattr(self, name)
            need(self, isinstance(v, int) and v >= 0, name, "must be a non-negative int")
        for name in ("actor_mlp", "critic_mlp", "mag_gnn_features"):
            need(
                self,
                all(isinstance(v, int) and v >= 1 for v in getattr(self, name)),
                name,
                "must be a sequence of positive ints",
            )
        need(self, len(self.mag_gnn_features) >= 1, "mag_gnn_features", "must have at least one layer")
        need(self, self.mean_init_gain > 0, "mean_init_gain", "must be > 0")
        need(self, math.isfinite(self.log_std_init), "log_std_init", "must be finite")
        need(
            self, 0.0 < self.lru_r_min < self.lru_r_max < 1.0, "lru_r_min", "must satisfy 0 < lru_r_min < lru_r_max < 1"
        )
        need(self, self.lru_max_phase > 0, "lru_max_phase", "must be > 0")
        need(self, self.m_max > 0 and math.isfinite(self.m_max), "m_max", "must be finite and > 0")
        need(self, isinstance(self.washout, (int, float)) and 0.0 <= self.washout < 1.0, "washout", "must be in [0, 1)")
        need(
            self,
            isinstance(self.magnitude_gain, (int, float))
            and math.isfinite(self.magnitude_gain)
            and self.magnitude_gain >= 0,
            "magnitude_gain",
            "must be a finite number >= 0 (0: no prescribed gain)",
        )
        need(
            self,
            self.mag_init_scale > 0 and math.isfinite(self.mag_init_scale),
            "mag_init_scale",
            "must be finite and > 0",
        )
        need(self, self.kp > 0 and math.isfinite(self.kp), "kp", "must be finite and > 0")
        need(self, 0.0 < self.eps < 1.0, "eps", "must be in (0, 1)")
        need(self, 0.0 < self.direction_clip < 1.0, "direction_clip", "must be in (0, 1)")
        need(
            self,
            self.no_stability_action in NO_STABILITY_ACTIONS,
            "no_stability_action",
            f"must be one of {NO_STABILITY_ACTIONS}",
        )
        need(
            self,
            self.no_stability_action == "gaussian" or self.variant == "no_stability",
            "no_stability_action",
            "only applies to variant 'no_stability' (the MAD variants squash by construction)",
        )
        need(
            self,
            self.num_agents is None or (isinstance(self.num_agents, int) and self.num_agents >= 1),
            "num_agents",
            "must be None or a positive int",
        )


# --------------------------------------------------------------------------------------------
# carries


def reset_carry(carry: PolicyCarry, reset) -> PolicyCarry:
    """Zero the carry where ``reset`` (a bool scalar, or one per leading batch entry) is true."""

    def f(c):
        r = jnp.asarray(reset, bool)
        r = r.reshape(r.shape + (1,) * (c.ndim - r.ndim))
        return jnp.where(r, jnp.zeros_like(c), c)

    return jax.tree_util.tree_map(f, carry)


# --------------------------------------------------------------------------------------------
# the policy object


def dummy_observation(spec: SystemSpec, num_agents: Optional[int] = None) -> GraphObs:
    """A zero observation of the system ``spec`` (``num_agents`` agent slots if given), for ``init``:
    parameter shapes depend on the sizes only."""
    a = spec.max_agents if num_agents is None else num_agents
    e = max(spec.num_nodes, a)
    z = lambda *shape: jnp.zeros(shape, jnp.float32)
    return GraphObs(
        agent_obs=z(a, spec.obs_dim),
        nodes=z(e, spec.node_dim),
        node_type=jnp.zeros((e,), jnp.int32),
        node_mask=jnp.ones((e,), bool),
        adj=jnp.zeros((e, e), bool),
        edges=z(e, e, spec.edge_dim),
        frame=z(e, spec.node_dim),
        agent_node=jnp.arange(a, dtype=jnp.int32),
        agent_mask=jnp.ones((a,), bool),
        disturbance=z(a, spec.disturbance_dim),
        u_base=z(a, spec.action_dim),
        t=jnp.zeros((), jnp.int32),
    )


def count_params(tree) -> int:
    return int(sum(x.size for x in jax.tree_util.tree_leaves(tree)))


class Policy:
    """The policy's pure functions (all per environment; vmap over environments and time), built
    from its parts (``mad_gnn.variants.PolicyParts``): the actor (``networks.Actor``: the direction,
    the magnitude or none, the base controller's gain), the critic and the action distribution.

    ``init(key, obs=None) -> params {"actor": ..., "critic": ...}``; ``initial_carry(batch_shape=(),
    num_agents=None)``; ``act(params, carry, obs, key, deterministic=False) -> (carry, ActionRecord)``
    (the carry zeroed first where ``obs.t == 0``); ``step(params, carry, obs) -> (carry, StepOutput)``
    (no sampling, no reset) as ``heads(enc, recur(carry, enc))`` with ``enc = encode(obs)``;
    ``evaluate_sequence`` re-evaluates stored actions; ``log_prob``, ``entropy``, ``value``,
    ``num_params``, ``magnitude_gain_bound``, ``magnitude_unsaturated``.
    """

    def __init__(self, config: PolicyConfig, spec: SystemSpec, parts: PolicyParts):
        self.config, self.spec, self.parts = config, spec, parts
        self.distribution = parts.distribution
        self.actor_module = Actor(
            direction=parts.direction,
            magnitude=parts.magnitude,
            distribution=parts.distribution,
            action_dim=spec.action_dim,
            m_max=config.m_max,
            kp=config.kp,
            learn_kp=config.learn_kp,
            team_size=parts.team_size,
            washout=config.washout,
        )
        self.critic_module = parts.critic
        self.num_agents = spec.max_agents if config.num_agents is None else config.num_agents
        self._init = jax.jit(self._init_params)

    # -- parameters and state ------------------------------------------------------------------
    def initial_carry(self, batch_shape=(), num_agents=None) -> PolicyCarry:
        """Zeros: per agent (``num_agents``, default the spec's ``max_agents``), or per team for a
        team-sized actor."""
        parts, config = self.parts, self.config
        agents = () if parts.team_size is not None else (self.spec.max_agents if num_agents is None else num_agents,)
        batch = tuple(batch_shape) + agents
        n_lru = 0 if parts.magnitude is None else config.lru_states
        n_washout = parts.lru_input_width if parts.magnitude is not None and config.washout > 0 else 0
        return PolicyCarry(
            lru=jnp.zeros(batch + (n_lru,), jnp.complex64),
            gru=jnp.zeros(batch + (config.gru_hidden,), jnp.float32),
            washout=jnp.zeros(batch + (n_washout,), jnp.float32),
        )

    def _init_params(self, key, obs):
        k_actor, k_critic = jax.random.split(key)
        carry = self.initial_carry(num_agents=obs.agent_obs.shape[-2])
        return {
            "actor": self.actor_module.init(k_actor, carry, obs)["params"],
            "critic": self.critic_module.init(k_critic, obs)["params"],
        }

    def init(self, key, obs=None):
        """Parameters ``{"actor": ..., "critic": ...}``; ``obs`` (one environment) fixes the shapes of
        the team-sized parts (default: a zero observation of ``spec``)."""
        if obs is None:
            obs = dummy_observation(self.spec, self.num_agents)
        return self._init(key, obs)

    def num_params(self, params) -> dict:
        """``{"actor", "critic", "total", "actor/direction", "actor/magnitude"}`` parameter counts."""
        counts = {"actor": count_params(params["actor"]), "critic": count_params(params["critic"])}
        counts["total"] = counts["actor"] + counts["critic"]
        for part in ("direction", "magnitude"):
            if part in params["actor"]:
                counts[f"actor/{part}"] = count_params(params["actor"][part])
        return counts

    # -- one step ------------------------------------------------------------------------------
    def step(self, params, carry, obs):
        return self.actor_module.apply({"params": params["actor"]}, carry, obs)

    def encode(self, params, obs) -> Encoding:
        """The non-recurrent part of ``step`` (graph networks, MLPs, base controller)."""
        return self.actor_module.apply({"params": params["actor"]}, obs, method=Actor.encode)

    def recur(self, params, carry, enc):
        """The GRU and LRU state updates."""
        return self.actor_module.apply({"params": params["actor"]}, carry, enc, method=Actor.recur)

    def heads(self, params, enc, carry) -> StepOutput:
        return self.actor_module.apply({"params": params["actor"]}, enc, carry, method=Actor.heads)

    def act(self, params, carry, obs, key, deterministic: bool = False):
        """``(carry, ActionRecord)``: the action sampled (``y = mu`` when ``deterministic``) and what
        its re-evaluation needs; the sampled log-probability goes through the re-evaluation path, so
        at equal parameters the PPO ratio is 1."""
        carry = reset_carry(carry, obs.t == 0)
        carry, out = self.step(params, carry, obs)
        mask = obs.agent_mask
        if deterministic:
            noise = jnp.zeros_like(out.mean)
        else:
            noise = jax.random.normal(key, out.mean.shape, out.mean.dtype)
        action, direction = self.distribution.sample(out, noise)
        m = mask[:, None]
        partial = ActionRecord(
            action=jnp.where(m, action, 0.0),
            log_prob=None,
            u_base=jnp.where(m, out.u_base, 0.0),
            magnitude=jnp.where(mask, out.magnitude, 0.0),
            direction=jnp.where(m, direction, 0.0),
            entropy=jnp.where(mask, gaussian_entropy(out.log_std, mask.shape), 0.0),
            mean=jnp.where(m, out.mean, 0.0),
            noise=jnp.where(m, noise, 0.0),
        )
        return carry, partial.replace(log_prob=self.log_prob(out, partial, mask))

    # -- log-probabilities of stored actions ---------------------------------------------------
    def log_prob(self, out: StepOutput, record: ActionRecord, agent_mask=None):
        """``log pi`` of the stored ``record`` under the actor outputs ``out`` (PPO ratio numerator)."""
        lp = self.distribution.log_prob(out, record)
        return lp if agent_mask is None else jnp.where(agent_mask, lp, 0.0)

    def entropy(self, out: StepOutput, record: ActionRecord, agent_mask, kind: str = "gaussian"):
        """Entropy bonus per agent, of ``kind`` (``mad_gnn.distributions.ENTROPIES``), zero for padded agents."""
        check_entropy_kind(kind)
        return jnp.where(agent_mask, self.distribution.entropy(out, record, kind), 0.0)

    def evaluate_sequence(
        self, params, obs_seq, actions_seq: ActionRecord, resets=None, carry0=None, entropy_kind: str = "gaussian"
    ):
        """Re-evaluate ``log pi`` of ``T`` stored actions, re-running the recurrences (exact BPTT).

        The graph networks have no memory, so they run on all ``T`` steps at once (``encode``);
        only the GRU and LRU state updates are scanned over time (``recur``), then the heads run on
        all steps at once. These are the operations of ``step``, so at unchanged parameters the
        log-probabilities equal the sampled ones up to float32 rounding (XLA rounds a batch over
        time differently from one step). ``resets (T,)`` bool (default ``obs_seq.t == 0``) zero the
        carry before that step; ``carry0`` (default zeros) is the carry before step 0;
        ``entropy_kind`` picks the entropy returned (see ``entropy``)."""
        if resets is None:
            resets = obs_seq.t == 0
        if carry0 is None:
            carry0 = self.initial_carry(num_agents=obs_seq.agent_obs.shape[-2])
        enc = jax.vmap(self.encode, in_axes=(None, 0))(params, obs_seq)

        def body(carry, inp):
            e, reset = inp
            carry = self.recur(params, reset_carry(carry, reset), e)
            return carry, carry

        _, carries = jax.lax.scan(body, carry0, (enc, jnp.asarray(resets, bool)))
        out = jax.vmap(self.heads, in_axes=(None, 0, 0))(params, enc, carries)
        lp = jax.vmap(self.log_prob)(out, actions_seq, obs_seq.agent_mask)
        ent = jax.vmap(lambda o, r, m: self.entropy(o, r, m, entropy_kind))(out, actions_seq, obs_seq.agent_mask)
        return lp, ent

    # -- the critic and the magnitude operator -------------------------------------------------
    def value(self, params, obs):
        return self.critic_module.apply({"params": params["critic"]}, obs)

    def magnitude_gain_bound(self, params, max_degree=None):
        """Upper bound on the l2 gain of ``w -> SSM(Phi(w))`` (>= gain of ``w -> M``, since
        ``|min(|s|, m_max)| <= |s|``, and of the washout's input, whose gain is below 1): the
        magnitude part's ``gain_bound`` (Corollary 1), with the LRU's H-infinity norm bounded on a
        frequency grid (``mad_gnn.lru.ssm_hinf_gain_bound``); ``magnitude_gain`` itself when one is
        prescribed.

        ``max_degree``: the largest node degree of the disturbance graphs the bound must cover
        (``None``: ``E - 1`` for the system's ``E`` nodes, i.e. every graph)."""
        if self.parts.magnitude is None:
            raise ValueError(f"variant {self.config.variant!r} has no magnitude operator")
        if max_degree is None:
            max_degree = self.spec.num_nodes - 1
        return type(self.parts.magnitude).gain_bound(params["actor"]["magnitude"], self.config, max_degree)

    def magnitude_unsaturated(self, params, xi, obs):
        """``(xi, SSM output (A, mag_out_dim))`` before the norm and ``m_max``."""
        return self.actor_module.apply({"params": params["actor"]}, xi, obs, method=Actor.magnitude_unsaturated)


def make_policy(config: PolicyConfig, spec: SystemSpec, parts: Optional[PolicyParts] = None) -> Policy:
    """The policy for ``config`` on a system of sizes ``spec`` (``system.spec(params)``,
    ``envs.system``), from its parts (default: ``config.variant``'s, ``mad_gnn.variants``).

    Parameters do not depend on N for the GNN parts: params from a policy made at N=5 work with
    the functions of a policy made at N=50 (and the functions infer N from the observation).
    """
    check_cpu_scheduler("mad_gnn.policy.make_policy")
    if not isinstance(config, PolicyConfig):
        raise TypeError(f"config must be a PolicyConfig, got {type(config).__name__}")
    if not isinstance(spec, SystemSpec):
        raise TypeError(f"spec must be an envs.system.SystemSpec (system.spec(params)), got {type(spec).__name__}")
    parts = policy_parts(config, spec) if parts is None else parts
    if config.magnitude_gain > 0 and parts.magnitude is None:
        raise ValueError(
            f"PolicyConfig.magnitude_gain: variant {config.variant!r} has no magnitude operator to prescribe a gain to"
        )
    if parts.team_size is not None and parts.team_size != spec.max_agents:
        raise ValueError(
            f"PolicyConfig.num_agents={parts.team_size} differs from the system's max_agents={spec.max_agents}: "
            f"variant {config.variant!r} has a centralized part that only runs at its training N"
        )
    return Policy(config, spec, parts)


def parameter_counts(spec: SystemSpec, variants: Sequence[str] = VARIANTS, **overrides) -> dict:
    """``{variant: {"actor": n, "critic": n, "total": n, ...}}`` on a system of sizes ``spec``."""
    out = {}
    for v in variants:
        pol = make_policy(PolicyConfig(variant=v, **overrides), spec)
        params = jax.eval_shape(pol.init, jax.random.PRNGKey(0))
        out[v] = pol.num_params(params)
    return out


# --------------------------------------------------------------------------------------------
# empirical gain of the magnitude operator


def estimate_magnitude_gain(
    policy: Policy, params, obs, key, horizon: int = 20, steps: int = 200, lr: float = 0.05, restarts: int = 2
):
    """Estimate ``sup_w ||SSM(Phi(w))||_2 / ||w||_2`` by gradient ascent over disturbance sequences.

    ``obs`` fixes the graph (adjacency, masks); the disturbance ``w (horizon, A, 4)`` is the free
    variable (rows of padded agents are masked). Gradient ascent (Adam) on ``log ||M(w)|| -
    log ||w||`` from ``restarts`` random starts; returns the best ratio seen. Uses the unsaturated
    magnitude, so it is a lower bound on the true gain and must never exceed
    ``policy.magnitude_gain_bound``.
    """
    import optax

    a = obs.agent_obs.shape[-2]
    xi0 = policy.initial_carry(num_agents=a).lru
    wmask = obs.agent_mask[None, :, None].astype(jnp.float32)

    def ratio_log(w):
        w = w * wmask

        def body(xi, w_t):
            xi, s = policy.magnitude_unsaturated(params, xi, obs.replace(disturbance=w_t, t=jnp.ones((), jnp.int32)))
            return xi, s

        _, s = jax.lax.scan(body, xi0, w)
        num = jnp.sum(s**2 * obs.agent_mask[:, None])
        return 0.5 * (jnp.log(num + 1e-30) - jnp.log(jnp.sum(w**2) + 1e-30))

    opt = optax.adam(lr)
    grad = jax.value_and_grad(ratio_log)

    def run(k):
        w = jax.random.normal(k, (horizon, a, policy.spec.disturbance_dim))

        def body(c, _):
            w, st, best = c
            val, g = grad(w)
            upd, st = opt.update(jax.tree_util.tree_map(lambda x: -x, g), st)
            return (optax.apply_updates(w, upd), st, jnp.maximum(best, val)), None

        (w, _, best), _ = jax.lax.scan(body, (w, opt.init(w), -jnp.inf), None, length=steps)
        return jnp.maximum(best, ratio_log(w))

    best = jax.vmap(run)(jax.random.split(key, restarts))
    return jnp.exp(jnp.max(best))


def magnitude_gain_report(policy: Policy, params, obs, key, **kwargs) -> dict:
    """``{"estimate": empirical sup ||M(w)||/||w||, "bound": analytic gamma(SSM) gamma(Phi)}`` on the
    graph of ``obs`` (the bound uses that graph's maximum degree)."""
    max_degree = jnp.max(obs.in_degree())
    return {
        "estimate": estimate_magnitude_gain(policy, params, obs, key, **kwargs),
        "bound": policy.magnitude_gain_bound(params, max_degree),
    }
