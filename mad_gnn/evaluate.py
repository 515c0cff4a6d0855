"""Evaluation of trained parameters on any team size, as one vmapped program.

Every (team size, episode) pair is one environment of a padded scenario with ``max_agents =
max(sizes)``: the team size is data, so all sizes share one compiled program. Actions are
deterministic (``y = mu``) and the disturbance is on, as in the paper's Table 1. Episodes run in
chunks (``lax.map`` with ``batch_size``) to bound memory at large N.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mad_gnn.config import TrainConfig
from mad_gnn.policy import make_policy
from mad_gnn.rollout import rollout as run_episode


def actor_config(config: TrainConfig):
    """The policy config used to *act*: the MLP-critic ablation's actor is the MAD-GNN actor, and
    evaluation never needs the critic, so that variant runs at any N."""
    policy = config.policy
    if policy.variant == "mlp_critic":
        policy = dataclasses.replace(policy, variant="mad_gnn")
    return policy


def check_sizes(config: TrainConfig, sizes: Sequence[int]) -> None:
    if config.variant == "centralized_actor":
        bad = [n for n in sizes if n != config.num_agents]
        if bad:
            raise ValueError(f"the centralized actor concatenates the observations of exactly N={config.num_agents} "
                             f"agents (its training N); it cannot run at N={bad}. Evaluate it at N={config.num_agents}.")
    if any(int(n) < 1 for n in sizes):
        raise ValueError(f"team sizes must be >= 1, got {list(sizes)}")


def make_rollout(config: TrainConfig, max_agents: int, deterministic: bool = True, record_states: bool = False,
                 system=None):
    """``rollout(params, key, num_agents) -> dict`` of one episode of the system padded to ``max_agents``:
    the team return, the system's episode metrics and the error-state norm after every step."""
    system = config.network_system if system is None else system
    env_params = system.with_max_agents(config.env, max_agents)
    pcfg = actor_config(config)
    if pcfg.centralized_actor:
        pcfg = dataclasses.replace(pcfg, num_agents=max_agents)
    policy = make_policy(pcfg, system.spec(env_params))

    def kept(state, obs):
        out = {"error_norm": jnp.linalg.norm(system.error_state(state, env_params))}
        return {**out, "state": state} if record_states else out

    def rollout(params, key, num_agents):
        traj, (_, start) = run_episode(system, env_params, policy, params, key, num_agents,
                                       deterministic=deterministic, extra=kept)
        result = {"team_return": traj.team_reward.sum(), **system.episode_metrics(traj.info, num_agents),
                  "error_norm": traj.extra["error_norm"]}
        if record_states:
            result["states"] = traj.extra["state"]
            result["initial_state"] = start
        return result

    return rollout


def evaluate(config: TrainConfig, params, sizes: Sequence[int], episodes: int = 100, seed: int = 0,
             chunk: int = 64, stacked: bool = False, system=None):
    """Per team size: mean and std of the team return per episode, and the mean of each of the
    system's episode metrics (navigation: goal-reach rate, collisions per agent).

    ``params`` holds ``{"actor": ...}`` (a critic, if present, is ignored). With ``stacked=True``
    its leaves have a leading seed axis: all seeds run in the same program (vmapped) and the
    result is a list with one dict per seed; otherwise one dict ``{N: {...}}``.
    """
    sizes = [int(n) for n in sizes]
    check_sizes(config, sizes)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    rollout = make_rollout(config, max(sizes), system=system)
    n_arr = jnp.repeat(jnp.asarray(sizes, jnp.int32), episodes)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(sizes) * episodes)
    actor = {"actor": params["actor"]}
    if not stacked:
        actor = jax.tree.map(lambda x: x[None], actor)

    @jax.jit
    def run(actor, keys, n_arr):
        def one_seed(p):
            return jax.lax.map(lambda kn: rollout(p, kn[0], kn[1]), (keys, n_arr), batch_size=min(chunk, len(keys)))
        return jax.vmap(one_seed)(actor)

    out = jax.device_get(run(actor, keys, n_arr))
    per_seed = []
    for s in range(out["team_return"].shape[0]):
        results = {}
        for i, n in enumerate(sizes):
            sl = slice(i * episodes, (i + 1) * episodes)
            ret = np.asarray(out["team_return"][s, sl], np.float64)
            results[n] = {
                "N": n, "episodes": episodes,
                "return_mean": float(ret.mean()), "return_std": float(ret.std()),
                "return_per_agent": float(ret.mean() / n),
                **{k: float(np.mean(v[s, sl])) for k, v in out.items() if k not in ("team_return", "error_norm")},
            }
        per_seed.append(results)
    return per_seed if stacked else per_seed[0]
