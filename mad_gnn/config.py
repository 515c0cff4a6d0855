"""One frozen dataclass for every hyperparameter of a training run, validated at the boundary.

``TrainConfig`` names the network system (``system``, looked up in ``envs.registry``) and nests
its parameters (``env``) and the policy's (``PolicyConfig``), so that a saved run is fully
described by one JSON file. ``from_flat``/``to_flat`` map it to and from
``{"lr": ..., "env.num_obstacles": ..., "policy.kp": ...}`` for the command line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any

from envs import registry
from envs.system import need
from mad_gnn.distributions import ENTROPIES
from mad_gnn.policy import VARIANTS, PolicyConfig
from mad_gnn.variants import policy_parts

# policy fields that the system's spec now sets (dropped when an older config.json is read)
_SPEC_FIELDS = ("num_entity_types",)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """PPO (Schulman et al. 2017) with the paper's settings as defaults.

    Sizes: an update collects ``num_envs`` whole episodes (``episode_length`` steps each, so
    3,200 env steps by default, as in the reference) and takes ``update_epochs`` x
    ``num_minibatches`` gradient steps on minibatches of whole episodes, so BPTT through the
    LRU and GRU is exact.
    """

    variant: str = "mad_gnn"
    # the network system (envs.registry): "navigation", "power_grid", a registered or installed name,
    # "module:CLASS" or "path/to/file.py:CLASS"
    system: str = "navigation"
    num_agents: int = 5  # team size trained on (the default of train(key)); data, not a shape
    env: Any = None  # the system's parameters (None: its defaults; a dict is read as their JSON form)
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    total_env_steps: int = 2_000_000
    num_envs: int = 128
    # passes over an update's episodes, and minibatches of whole episodes per pass: 2 x 16 (8 episodes
    # each) takes as many Adam steps as 4 x 8, each sample seen twice (docs/design_choices.md,
    # "Epochs and minibatches")
    update_epochs: int = 2
    num_minibatches: int = 16
    lr: float = 7e-4
    # the critic's own Adam learning rate (the actor's is lr; the original's critic: 7e-4), chosen with
    # policy.critic_layer_norm (docs/design_choices.md, "Critic")
    critic_lr: float = 3e-3
    # the magnitude operator's Adam step is lr * this (0 freezes it), applied after the actor's joint
    # clip and Adam (docs/design_choices.md, "Conditioning the magnitude for PPO")
    magnitude_lr_scale: float = 0.1
    target_kl: float = 0.0  # > 0: skip an update's remaining gradient steps once approx KL > 1.5 target_kl
    adam_eps: float = 1e-5
    max_grad_norm: float = 10.0
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    ent_coef: float = 0.01
    # "gaussian": entropy of the pre-squash y (its gradient on log sigma is a constant +ent_coef);
    # "action": entropy of u = u_base + M tanh(y) at the stored action, the original's, whose
    # gradient is biased in M; "action_reparam": the same entropy, unbiased (ppo.py; the default:
    # docs/design_choices.md, "Entropy bonus")
    entropy_bonus: str = "action"
    vf_coef: float = 1.0
    huber_delta: float = 10.0
    value_norm: bool = True
    value_norm_beta: float = 0.99999
    normalize_advantages: bool = True
    # the paper's objective is the team reward R = sum_i r_i (what every metric reports). True credits
    # every agent with R; False (default) credits agent i with its own term r_i in the policy gradient
    # and the critic, leaving out the other agents' exploration noise (docs/design_choices.md,
    # "Own-reward credit")
    shared_reward: bool = False
    anneal_lr: bool = False
    seed: int = 0
    num_seeds: int = 1
    checkpoint_every: int = 50  # updates between checkpoints (the CLI runs in segments of this size)
    keep_checkpoints: int = 3

    def __post_init__(self):
        if not isinstance(self.system, str):
            raise ValueError(f"TrainConfig.system must be a system's name, got {self.system!r}")
        object.__setattr__(self, "system", registry.canonical(self.system))
        try:
            system = registry.get(self.system)
        except ValueError as e:
            raise ValueError(f"TrainConfig.system: {e}") from None
        if self.env is None:
            object.__setattr__(self, "env", system.default_params())
        elif isinstance(self.env, dict):
            object.__setattr__(self, "env", system.params_from_dict(self.env))
        elif not isinstance(self.env, system.params_class):
            raise ValueError(
                f"TrainConfig.env must be {system.params_class.__name__} (the parameters of system "
                f"{self.system!r}), got {type(self.env).__name__}"
            )
        if isinstance(self.policy, dict):  # built with the run's variant (fields like no_stability_action depend on it)
            object.__setattr__(self, "policy", PolicyConfig(**{**self.policy, "variant": self.variant}))
        # the policy's variant is the run's variant; one source of truth
        if self.policy.variant != self.variant:
            object.__setattr__(self, "policy", dataclasses.replace(self.policy, variant=self.variant))

        need(self, self.variant in VARIANTS, "variant", f"must be one of {VARIANTS}")
        need(self, self.entropy_bonus in ENTROPIES, "entropy_bonus", f"must be one of {ENTROPIES}")
        ints = (
            "num_agents",
            "total_env_steps",
            "num_envs",
            "update_epochs",
            "num_minibatches",
            "num_seeds",
            "checkpoint_every",
            "keep_checkpoints",
        )
        for name in ints:
            v = getattr(self, name)
            need(self, isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, "must be an int >= 1")
        need(self, isinstance(self.seed, int) and self.seed >= 0, "seed", "must be an int >= 0")
        need(
            self,
            self.num_agents <= self.env.max_agents,
            "num_agents",
            f"must be <= env.max_agents ({self.env.max_agents})",
        )
        need(
            self,
            self.num_envs % self.num_minibatches == 0,
            "num_minibatches",
            f"must divide num_envs ({self.num_envs})",
        )
        need(
            self,
            self.total_env_steps >= self.steps_per_update,
            "total_env_steps",
            f"must be at least one update ({self.steps_per_update} env steps)",
        )
        for name in ("lr", "critic_lr", "adam_eps", "max_grad_norm", "clip_eps", "huber_delta"):
            v = getattr(self, name)
            need(self, isinstance(v, (int, float)) and math.isfinite(v) and v > 0, name, "must be a finite number > 0")
        for name in ("ent_coef", "vf_coef", "magnitude_lr_scale", "target_kl"):
            v = getattr(self, name)
            need(
                self, isinstance(v, (int, float)) and math.isfinite(v) and v >= 0, name, "must be a finite number >= 0"
            )
        for name in ("gamma", "gae_lambda"):
            v = getattr(self, name)
            need(self, isinstance(v, (int, float)) and 0 <= v <= 1, name, "must be in [0, 1]")
        need(self, 0 < self.value_norm_beta < 1, "value_norm_beta", "must be in (0, 1)")
        team = policy_parts(self.policy, system.spec(self.env)).team_size
        if team is not None and self.num_agents != team:
            raise ValueError(
                f"TrainConfig.num_agents: variant {self.variant!r} only works at its training N, so "
                f"env.max_agents ({self.env.max_agents}) must equal num_agents ({self.num_agents})"
            )

    # derived sizes ------------------------------------------------------------------------
    @property
    def network_system(self):
        """The ``NetworkSystem`` that ``system`` names."""
        return registry.get(self.system)

    @property
    def steps_per_update(self) -> int:
        return self.num_envs * self.env.episode_length

    @property
    def num_updates(self) -> int:
        return self.total_env_steps // self.steps_per_update

    @property
    def minibatch_envs(self) -> int:
        return self.num_envs // self.num_minibatches

    # serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["env"] = {f.name: getattr(self.env, f.name) for f in dataclasses.fields(self.env)}
        d["policy"] = dataclasses.asdict(self.policy)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"TrainConfig: unknown field(s) {sorted(unknown)}")
        env = d.pop("env", {})
        policy = d.pop("policy", {})
        policy = {k: tuple(v) if isinstance(v, list) else v for k, v in policy.items() if k not in _SPEC_FIELDS}
        # the policy is built with the run's variant: its own copy of it may be stale (a flat
        # override of ``variant``), and fields such as no_stability_action are validated against it
        return cls(env=env, policy={**policy, "variant": d.get("variant", "mad_gnn")}, **d)

    def replace(self, **overrides) -> "TrainConfig":
        """``replace(lr=1e-3, **{"env.num_obstacles": 0, "policy.kp": 1.0})``. A new ``system``
        starts from that system's default parameters (plus the ``env.`` overrides given)."""
        flat = self.to_flat()
        if overrides.get("system", self.system) != self.system:
            flat = {k: v for k, v in flat.items() if not k.startswith("env.")}
        return self.from_flat({**flat, **overrides})

    def to_flat(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if dataclasses.is_dataclass(v):
                for g in dataclasses.fields(v):
                    out[f"{f.name}.{g.name}"] = getattr(v, g.name)
            else:
                out[f.name] = v
        return out

    @classmethod
    def from_flat(cls, flat: dict) -> "TrainConfig":
        top, nested = {}, {"env": {}, "policy": {}}
        for k, v in flat.items():
            if "." in k:
                group, name = k.split(".", 1)
                if group not in nested:
                    raise ValueError(f"TrainConfig: unknown field group {group!r} in {k!r}")
                nested[group][name] = v
            else:
                top[k] = v
        system = top.get("system", "navigation")
        try:
            env_cls = registry.get(system).params_class
        except ValueError as e:
            raise ValueError(f"TrainConfig.system: {e}") from None
        env_fields = {f.name for f in dataclasses.fields(env_cls)}
        pol_fields = {f.name for f in dataclasses.fields(PolicyConfig)}
        for group, fields in (("env", env_fields), ("policy", pol_fields)):
            bad = set(nested[group]) - fields
            if bad:
                where = f" (system {system!r})" if group == "env" else ""
                raise ValueError(f"TrainConfig: unknown field(s) {sorted(f'{group}.{b}' for b in bad)}{where}")
        return cls.from_dict({**top, "env": nested["env"], "policy": nested["policy"]})


def field_types(system: str = "navigation") -> dict[str, Any]:
    """Flat field name -> Python type, for building a command line (``env.`` fields of ``system``)."""
    out = {}
    env_cls = registry.get(system).params_class
    for cls, prefix in ((TrainConfig, ""), (env_cls, "env."), (PolicyConfig, "policy.")):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if prefix == "" and f.name in ("env", "policy"):
                continue
            out[prefix + f.name] = hints[f.name]
    return out
