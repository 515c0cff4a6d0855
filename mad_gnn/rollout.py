"""The rollout, written once: a policy acting on a network system for one episode.

Training, evaluation, the stability figure, the robustness sweeps and the probes all run this
function; they differ only in what they keep (``extra``) and in how many environments run at once
(``num_envs``). It is pure: ``jit`` it, ``vmap`` it over seeds, team sizes or system parameters.

Keys: ``k_reset, k_steps = split(key)``; step t uses ``k_act, k_env = split(split(k_steps, T)[t])``.
With ``num_envs = B`` each of these is split into B, one per environment.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from envs.system import GraphObs, NetworkSystem
from mad_gnn.policy import ActionRecord, Policy
from mad_gnn.xla import check_cpu_scheduler


def graph_overflow(obs: GraphObs) -> Optional[jax.Array]:
    """The links of ``G_c`` that the observation's neighbour lists could not hold, summed over the
    nodes (``(...)`` over leading axes), or ``None`` for a dense observation: what every command
    reports as the ``graph_overflow`` metric, for any system."""
    return None if obs.neighbours is None else jnp.sum(obs.neighbours.overflow, axis=-1)


class Transition(NamedTuple):
    """One step of an episode, stacked over time (``(T, [B,] ...)``)."""

    obs: GraphObs  # the observation the action was taken at
    record: ActionRecord  # the action and what its log-probability needs
    reward: jax.Array  # (A,) each agent's own reward after the step (the team reward is their sum)
    done: jax.Array  # ()
    info: Any  # the system's per-step diagnostics
    extra: Any  # extra(state after the step, obs after it) if given, else None

    @property
    def team_reward(self) -> jax.Array:
        return self.reward.sum(-1)


def rollout(
    system: NetworkSystem,
    env_params,
    policy: Policy,
    params,
    key: jax.Array,
    num_agents,
    num_envs: Optional[int] = None,
    deterministic: bool = False,
    length: Optional[int] = None,
    act: Optional[Callable] = None,
    extra: Optional[Callable] = None,
    controller: Optional[Callable] = None,
):
    """``(traj, start)``: one episode of ``length`` steps (default the system's episode length).

    ``params``: the policy's parameters (``{"actor": ...}`` suffices). ``num_envs``: ``None`` runs
    one environment unbatched, ``B`` runs B in one program (``traj`` leaves gain a B axis after
    time). ``act(params, carry, obs, key) -> (carry, ActionRecord)`` replaces the policy's sampling
    (a probe's action rule; default ``policy.act`` with ``deterministic``). ``extra(state, obs)``
    computes what a caller keeps of each new state (e.g. the error norm). ``controller(state) ->
    action`` acts on the plant's state instead (a reference controller, ``envs.system.
    ReferenceController``; ``policy`` then only needs an ``initial_carry``, e.g. ``NO_POLICY``).
    ``start`` is the ``(obs, state)`` of the reset.
    """
    check_cpu_scheduler("mad_gnn.rollout.rollout")
    if controller is not None:
        act = None  # replaced below: the controller reads the state, not the observation
    elif act is None:

        def act(p, carry, obs, k):
            return policy.act(p, carry, obs, k, deterministic=deterministic)

    length = system.spec(env_params).episode_length if length is None else length
    k_reset, k_steps = jax.random.split(key)
    batched = num_envs is not None

    def over_envs(f, *in_axes):
        return jax.vmap(f, in_axes=in_axes) if batched else f

    def split(k):
        return jax.random.split(k, num_envs) if batched else k

    reset = over_envs(lambda k: system.reset(k, env_params, num_agents), 0)
    obs, state = reset(split(k_reset))
    carry = policy.initial_carry((num_envs,) if batched else ())
    act_all = over_envs(act, None, 0, 0, 0)
    step_all = over_envs(lambda k, s, a: system.step(k, s, a, env_params), 0, 0, 0)
    extra_all = None if extra is None else over_envs(extra, 0, 0)

    def body(c, k):
        state, obs, carry = c
        k_act, k_env = jax.random.split(k)
        if controller is None:
            carry, record = act_all(params, carry, obs, split(k_act))
        else:
            record = state_record(over_envs(controller, 0)(state), obs)
        next_obs, state, reward, done, info = step_all(split(k_env), state, record.action)
        kept = None if extra_all is None else extra_all(state, next_obs)
        return (state, next_obs, carry), Transition(
            obs=obs, record=record, reward=reward, done=done, info=info, extra=kept
        )

    _, traj = jax.lax.scan(body, (state, obs, carry), jax.random.split(k_steps, length))
    return traj, (obs, state)


class _NoPolicy:
    """What ``rollout`` needs of a policy when a controller acts instead: an empty recurrent carry."""

    @staticmethod
    def initial_carry(batch_shape=(), num_agents=None):
        return ()


NO_POLICY = _NoPolicy()


def state_record(action: jax.Array, obs: GraphObs) -> ActionRecord:
    """The ``ActionRecord`` of an action that no policy sampled (a reference controller's): the
    action and ``u_base``, zeros elsewhere."""
    action = jnp.where(obs.agent_mask[..., None], action, 0.0).astype(obs.u_base.dtype)
    z1, z = jnp.zeros(action.shape[:-1], action.dtype), jnp.zeros_like(action)
    return ActionRecord(
        action=action, log_prob=z1, u_base=obs.u_base, magnitude=z1, direction=z, entropy=z1, mean=z, noise=z
    )


def states(
    system: NetworkSystem,
    env_params,
    policy: Policy,
    params,
    key: jax.Array,
    num_agents,
    length: int,
    deterministic: bool = True,
):
    """``(states, traj)``: one episode of ``rollout`` with its state trajectory ``(length + 1, ...)``,
    the reset state first (what figures and episode plots draw). The same key gives the same
    start and disturbance whatever the policy, since the policy draws from its own stream."""
    traj, (_, start) = rollout(
        system,
        env_params,
        policy,
        params,
        key,
        num_agents,
        deterministic=deterministic,
        length=length,
        extra=lambda state, obs: state,
    )
    return jax.tree.map(lambda s0, s: jnp.concatenate([s0[None], s]), start, traj.extra), traj
