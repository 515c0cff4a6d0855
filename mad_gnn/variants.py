"""The policy variants, each a short factory of its parts: a direction, a magnitude (or none), a
critic and an action distribution (``PolicyParts``). ``mad_gnn.policy.make_policy`` assembles
whatever parts it is given; nothing else knows a variant by its name.

Paper, Methodology and "Experiments" (the ablations):

* ``mad_gnn``, ours: GNN direction, GNN+SSM magnitude, the base controller, ``u = u_base + M tanh(y)``,
  GNN critic;
* ``no_stability``, ablation 1 (= InforMARL): no base controller, no magnitude; the action is the
  direction's Gaussian sample ``u = y`` (``no_stability_action "gaussian"``, the original code's)
  or ``u = tanh(y)`` (``"tanh"``, the paper's ``M_t = 1``); GNN critic;
* ``centralized_actor``, ablation 2: MAD with an MLP direction on the concatenated observations
  of all agents and the SSM magnitude on their concatenated disturbances (no GNN); only runs at
  its training N; GNN critic;
* ``mlp_critic``, ablation 3: the MAD actor with an MLP critic on the concatenated observations
  of all agents (a value only at the training N; the actor runs at any N).

A variant of your own is a factory ``(cfg, spec, num_agents) -> PolicyParts`` added to ``VARIANTS``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import flax.linen as nn

from envs.system import SystemSpec
from mad_gnn.distributions import GaussianAction, MADAction, TanhGaussianAction
from mad_gnn.networks import (
    CentralizedDirection,
    CentralizedMagnitude,
    GNNCritic,
    GNNDirection,
    GNNMagnitude,
    MLPCritic,
)


@dataclasses.dataclass(frozen=True)
class PolicyParts:
    """What a policy is made of. ``magnitude`` ``None``: no magnitude and no base controller.
    ``team_size``: the one team size the actor runs at (its direction and magnitude read the
    concatenated team, and their recurrent state has no agent axis), else ``None``; the critic
    checks its own. ``lru_input_width``: the width of the magnitude's LRU input ``z_t``, the size of
    its internal model of constant disturbances (``PolicyConfig.washout``)."""

    direction: nn.Module
    magnitude: Optional[nn.Module]
    critic: nn.Module
    distribution: Any
    team_size: Optional[int] = None
    lru_input_width: int = 0  # the width of the magnitude's z_t per agent (per team with a team_size)


def mad_distribution(cfg) -> MADAction:
    """``u = u_base + M tanh(y)``, with the config's numerics."""
    return MADAction(
        direction_clip=cfg.direction_clip, bound=cfg.bound_mean, magnitude_eps=cfg.eps, rebase=cfg.learn_kp
    )


def mad_gnn(cfg, spec: SystemSpec, num_agents: int) -> PolicyParts:
    return PolicyParts(
        direction=GNNDirection(cfg, spec),
        magnitude=GNNMagnitude(cfg),
        critic=GNNCritic(cfg, spec),
        distribution=mad_distribution(cfg),
        lru_input_width=cfg.mag_gnn_features[-1],
    )


def no_stability(cfg, spec: SystemSpec, num_agents: int) -> PolicyParts:
    squash = cfg.no_stability_action == "tanh"
    distribution = TanhGaussianAction(cfg.direction_clip, cfg.bound_mean) if squash else GaussianAction()
    return PolicyParts(
        direction=GNNDirection(cfg, spec), magnitude=None, critic=GNNCritic(cfg, spec), distribution=distribution
    )


def centralized_actor(cfg, spec: SystemSpec, num_agents: int) -> PolicyParts:
    return PolicyParts(
        direction=CentralizedDirection(cfg, spec, num_agents),
        magnitude=CentralizedMagnitude(cfg, num_agents),
        critic=GNNCritic(cfg, spec),
        distribution=mad_distribution(cfg),
        team_size=num_agents,
        lru_input_width=num_agents * spec.disturbance_dim,
    )


def mlp_critic(cfg, spec: SystemSpec, num_agents: int) -> PolicyParts:
    return PolicyParts(
        direction=GNNDirection(cfg, spec),
        magnitude=GNNMagnitude(cfg),
        critic=MLPCritic(cfg, spec, num_agents),
        distribution=mad_distribution(cfg),
        lru_input_width=cfg.mag_gnn_features[-1],
    )


VARIANTS: dict[str, Callable[..., PolicyParts]] = {
    "mad_gnn": mad_gnn,
    "no_stability": no_stability,
    "centralized_actor": centralized_actor,
    "mlp_critic": mlp_critic,
}


def policy_parts(cfg, spec: SystemSpec) -> PolicyParts:
    """The parts of ``cfg.variant`` on a system of sizes ``spec``, its team-sized parts at
    ``cfg.num_agents`` (default the system's ``max_agents``)."""
    num_agents = spec.max_agents if cfg.num_agents is None else cfg.num_agents
    return VARIANTS[cfg.variant](cfg, spec, num_agents)
