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

from envs import navigation as nav
from mad_gnn.config import TrainConfig
from mad_gnn.policy import make_policy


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


def make_rollout(config: TrainConfig, max_agents: int, deterministic: bool = True, record_states: bool = False):
    """``rollout(params, key, num_agents) -> dict`` of one episode in a scenario padded to ``max_agents``."""
    env_params = dataclasses.replace(config.env, max_agents=max_agents)
    pcfg = actor_config(config)
    if pcfg.centralized_actor:
        pcfg = dataclasses.replace(pcfg, num_agents=max_agents)
    policy = make_policy(pcfg, env_params)

    def rollout(params, key, num_agents):
        k_reset, k_steps = jax.random.split(key)
        state, obs = nav.reset(k_reset, env_params, num_agents)
        carry = policy.initial_carry()

        def body(c, k):
            state, obs, carry = c
            k_act, k_env = jax.random.split(k)
            carry, rec = policy.act(params, carry, obs, k_act, deterministic=deterministic)
            state, obs, r, team, done, info = nav.step(k_env, state, rec.action, env_params)
            out = {"team_reward": team, "info": info, "error_norm": jnp.linalg.norm(nav.error_state(state))}
            if record_states:
                out["state"] = state
            return (state, obs, carry), out

        (final, _, _), traj = jax.lax.scan(body, (state, obs, carry), jax.random.split(k_steps, env_params.episode_length))
        n = jnp.asarray(num_agents, jnp.float32)
        info = traj["info"]
        collided = (info.agent_collisions > 0) | info.obstacle_collisions
        result = {
            "team_return": traj["team_reward"].sum(),
            "goal_reach_rate": info.goal_reached[-1].sum() / n,
            "collisions_per_agent": collided.sum() / n,
            "error_norm": traj["error_norm"],
        }
        if record_states:
            result["states"] = traj["state"]
            result["initial_state"] = state
        return result

    return rollout


def evaluate(config: TrainConfig, params, sizes: Sequence[int], episodes: int = 100, seed: int = 0,
             chunk: int = 64, stacked: bool = False):
    """Per team size: mean and std of the team return per episode, goal-reach rate, collisions per agent.

    ``params`` holds ``{"actor": ...}`` (a critic, if present, is ignored). With ``stacked=True``
    its leaves have a leading seed axis: all seeds run in the same program (vmapped) and the
    result is a list with one dict per seed; otherwise one dict ``{N: {...}}``.
    """
    sizes = [int(n) for n in sizes]
    check_sizes(config, sizes)
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    rollout = make_rollout(config, max(sizes))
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
                "goal_reach_rate": float(np.mean(out["goal_reach_rate"][s, sl])),
                "collisions_per_agent": float(np.mean(out["collisions_per_agent"][s, sl])),
            }
        per_seed.append(results)
    return per_seed if stacked else per_seed[0]
