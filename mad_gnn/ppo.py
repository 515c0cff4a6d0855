"""End-to-end jitted PPO: rollouts and updates as one program of nested ``lax.scan``.

``make_train(config)`` returns a pure ``train(key, num_agents=None)``; ``jax.vmap(train)``
runs many seeds (and team sizes: ``num_agents`` is data) in one compiled program. The system is
``config.system`` (``envs.registry``), or any ``NetworkSystem`` passed as ``system=``.
``make_trainer(config)`` exposes the pieces (``init``, ``update``, ``run``) that the command line
uses to run in segments with checkpoints in between; ``train`` is ``run(init(key), all)``.

Structure of one update (PureJaxRL style):
  1. reset ``num_envs`` environments and roll out one whole episode with the current policy
     (``mad_gnn.rollout``: a scan over ``episode_length`` steps), storing observations and
     ``ActionRecord``s;
  2. values of every stored observation (the critic is not recurrent), GAE with the episode end
     terminal, every agent credited with its own reward (or the team's, ``shared_reward``);
  3. ``update_epochs`` x ``num_minibatches`` gradient steps (scan over epochs, then over
     minibatches of whole episodes); each re-runs the LRU and GRU over the episodes from their
     zero initial state, so BPTT is exact and no stored recurrent state goes stale.

Entropy bonus (``config.entropy_bonus``): ``"gaussian"`` is the entropy of the Gaussian over the
pre-squash direction sample ``y``. Its gradient on the state-independent ``log sigma`` is a
constant, so it widens sigma without limit. ``"action"``, the original implementation's bonus, is
the entropy of ``u`` at the stored action: the Gaussian's plus the log-det-Jacobian
``m log M + sum log(1 - tanh^2 y)`` (``distributions.mad_log_det_jacobian``), which limits itself
(saturating tanh costs entropy) and also rewards a larger M. Its gradient holds the stored u fixed
while M moves, so the reconstructed direction moves too: per unit log M it is ``m + 2 sum D^2 /
(1 - D^2)``, about 14 at sigma = 1 instead of the true ``m = 2``, and at ``ent_coef`` 0.01 it is
~15 times the policy gradient's own signal on M (which is noise at 128 episodes), so M grows in
every run whatever it does to the return. ``"action_reparam"`` (``distributions.mad_action_entropy``) is
the same quantity with ``y = mu + sigma eps`` re-drawn from the stored ``eps``: unbiased in value
and gradient.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.system import NetworkSystem, check_system
from mad_gnn.config import TrainConfig
from mad_gnn.conformance import check_spec
from mad_gnn.loss import LossCoefficients, ValueNorm, explained_variance, gae, masked_mean, ppo_loss
from mad_gnn.policy import make_policy
from mad_gnn.rollout import Transition, graph_overflow
from mad_gnn.rollout import rollout as run_episode
from mad_gnn.xla import check_cpu_scheduler

# --------------------------------------------------------------------------------------------
# state


@struct.dataclass
class RunnerState:
    params: Any
    opt_state: Any
    value_norm: ValueNorm
    key: jax.Array
    num_agents: jax.Array  # () int32, team size of this run
    update: jax.Array  # () int32, updates done


class Trainer(NamedTuple):
    config: TrainConfig
    system: NetworkSystem
    policy: Any
    init: Callable  # (key, num_agents=None) -> RunnerState
    rollout: Callable  # (params, key, num_agents) -> Transition (T, num_envs, ...)
    advantages: Callable  # (params, traj, value_norm) -> (adv, targets, value_norm, values)
    schedule: Callable  # key -> (update_epochs, num_minibatches, minibatch_envs) episode indices
    loss: Callable  # (params, (traj, adv, targets), value_norm) -> (loss, stats): one minibatch's PPO loss
    update: Callable  # RunnerState -> (RunnerState, metrics)
    run: Callable  # (RunnerState, num_updates: static int) -> (RunnerState, metrics stacked over updates)


def _zeros_like(shapes):
    """Zeros for a tree of ``jax.ShapeDtypeStruct`` (from ``jax.eval_shape``): the outputs of a
    ``lax.cond`` branch that skips."""
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _optimizer(config: TrainConfig, params) -> optax.GradientTransformation:
    """Separate Adam for actor and critic (each with its own global-norm clip), as MAPPO."""

    def schedule(lr):
        if not config.anneal_lr:
            return lr
        steps = config.num_updates * config.update_epochs * config.num_minibatches
        return optax.linear_schedule(lr, 0.0, steps)

    def chain(lr):
        return optax.chain(
            optax.clip_by_global_norm(config.max_grad_norm), optax.adam(schedule(lr), eps=config.adam_eps)
        )

    labels = {k: ("critic" if k == "critic" else "actor") for k in params}
    tx = optax.multi_transform({"actor": chain(config.lr), "critic": chain(config.critic_lr)}, labels)
    if config.magnitude_lr_scale == 1.0 or "magnitude" not in params.get("actor", {}):
        return tx
    # the magnitude operator's steps are scaled after the actor's joint clip and Adam (see TrainConfig)
    is_mag = {k: jax.tree.map(lambda _: False, v) for k, v in params.items()}
    is_mag["actor"] = {k: jax.tree.map(lambda _: k == "magnitude", v) for k, v in params["actor"].items()}
    return optax.chain(tx, optax.masked(optax.scale(config.magnitude_lr_scale), is_mag))


def _init(config: TrainConfig, policy, key, num_agents=None) -> RunnerState:
    """A run's start: fresh parameters and optimiser state, an empty value normaliser, update 0."""
    n = config.num_agents if num_agents is None else num_agents
    k_params, k_run = jax.random.split(key)
    params = policy.init(k_params)
    opt_state = _optimizer(config, params).init(params)
    return RunnerState(
        params=params,
        opt_state=opt_state,
        value_norm=ValueNorm.create(),
        key=k_run,
        num_agents=jnp.asarray(n, jnp.int32),
        update=jnp.zeros((), jnp.int32),
    )


def _rollout(config: TrainConfig, system: NetworkSystem, policy, params, key, num_agents) -> Transition:
    """One whole episode in each of ``num_envs`` environments with the current policy, (T, num_envs, ...)."""
    return run_episode(system, config.env, policy, params, key, num_agents, num_envs=config.num_envs)[0]


def _values(policy, params, obs):
    """The critic's value of every stored observation, (T, B, A) (the critic is not recurrent)."""
    return jax.vmap(jax.vmap(policy.value, in_axes=(None, 0)), in_axes=(None, 0))(params, obs)


def _advantages(config: TrainConfig, policy, params, traj: Transition, value_norm: ValueNorm):
    """``(adv, targets, value_norm, values)`` of a rollout, each (T, B, A) but the norm.

    Every real agent is credited with the team reward (``shared_reward``) or its own; the
    value normaliser and the advantage normalisation see only real agents, and padded slots
    get advantage 0, so they add nothing to the loss. ``values`` are the critic's estimates
    before it has trained on these episodes (for the held-out explained variance)."""
    mask = traj.obs.agent_mask
    v = _values(policy, params, traj.obs)
    v = value_norm.denormalize(v) if config.value_norm else v
    reward = traj.team_reward if config.shared_reward else traj.reward
    adv, targets = gae(reward, v, config.gamma, config.gae_lambda)
    new_norm = value_norm.update(targets, mask, config.value_norm_beta) if config.value_norm else value_norm
    if config.normalize_advantages:
        mu = masked_mean(adv, mask)
        sd = jnp.sqrt(masked_mean((adv - mu) ** 2, mask))
        adv = (adv - mu) / (sd + 1e-8)
    return jnp.where(mask, adv, 0.0), targets, new_norm, v


def _schedule(config: TrainConfig, key):
    """Minibatches of whole episodes, (update_epochs, num_minibatches, minibatch_envs): each
    epoch is a fresh permutation, so every episode is used exactly once per epoch."""
    perms = jax.vmap(lambda k: jax.random.permutation(k, config.num_envs))(jax.random.split(key, config.update_epochs))
    return perms.reshape(config.update_epochs, config.num_minibatches, config.minibatch_envs)


def _loss(config: TrainConfig, policy, resets, params, batch, value_norm):
    """One minibatch's PPO loss, ``(loss, stats)`` (``loss.ppo_loss``). The log pi and entropy of the
    stored actions re-run the LRU and GRU over the episodes from their zero initial state
    (``resets``: True at each episode's first step), so BPTT is exact."""
    traj, adv, targets = batch
    evaluate = partial(policy.evaluate_sequence, entropy_kind=config.entropy_bonus)
    logp, entropy = jax.vmap(evaluate, in_axes=(None, 1, 1, None), out_axes=1)(params, traj.obs, traj.record, resets)
    v_pred = _values(policy, params, traj.obs)  # normalised predictions when value_norm is on
    v_target = value_norm.normalize(targets) if config.value_norm else targets
    coefficients = LossCoefficients(
        clip_eps=config.clip_eps, vf_coef=config.vf_coef, ent_coef=config.ent_coef, huber_delta=config.huber_delta
    )
    return ppo_loss(logp, traj.record.log_prob, adv, v_pred, v_target, entropy, traj.obs.agent_mask, coefficients)


def _gradient_step(config: TrainConfig, loss, tx, data, value_norm, params, opt_state, idx):
    """One gradient step on the minibatch of episodes ``idx`` of ``data`` (``(traj, adv, targets)``):
    ``(params, opt_state, stop, stats)``. KL early stop (as Stable-Baselines3): with ``target_kl`` > 0,
    a step whose pre-step KL is already past 1.5 x target_kl is not applied (``stop``)."""
    batch = jax.tree.map(lambda x: jnp.take(x, idx, axis=1), data)
    (value, stats), grads = jax.value_and_grad(loss, has_aux=True)(params, batch, value_norm)
    updates, new_opt = tx.update(grads, opt_state, params)
    new_params = optax.apply_updates(params, updates)
    stats = {**stats, "loss": value, "grad_norm": optax.tree.norm(grads)}
    if config.target_kl <= 0:
        return new_params, new_opt, jnp.asarray(False), {**stats, "taken": jnp.asarray(True)}
    stop = stats["approx_kl"] > 1.5 * config.target_kl
    keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(stop, b, a), new, old)
    return keep(new_params, params), keep(new_opt, opt_state), stop, {**stats, "taken": ~stop}


def _train_epochs(config: TrainConfig, loss, params, opt_state, data, value_norm, perms):
    """The gradient steps of an update: a scan over epochs, then over the minibatches of ``perms``
    (``_schedule``). Returns ``(params, opt_state, stats)``, stats (update_epochs, num_minibatches).
    Once a step stops on the KL, the update's remaining steps are skipped, with zero stats."""
    step = partial(_gradient_step, config, loss, _optimizer(config, params), data, value_norm)

    def skipped(params, opt_state, idx):
        return params, opt_state, jnp.asarray(True), _zeros_like(jax.eval_shape(step, params, opt_state, idx)[3])

    def minibatch(carry, idx):
        params, opt_state, stopped = carry
        if config.target_kl <= 0:
            params, opt_state, _, stats = step(params, opt_state, idx)
            return (params, opt_state, stopped), stats
        # lax.cond runs one branch: on CPU/GPU the skipped steps cost nothing (under vmap both run)
        params, opt_state, stop, stats = jax.lax.cond(stopped, skipped, step, params, opt_state, idx)
        return (params, opt_state, stopped | stop), stats

    def epoch(carry, perm):
        return jax.lax.scan(minibatch, carry, perm)

    (params, opt_state, _), stats = jax.lax.scan(epoch, (params, opt_state, jnp.asarray(False)), perms)
    return params, opt_state, stats


def _update_metrics(
    config: TrainConfig, system: NetworkSystem, runner: RunnerState, traj, values, targets, stats, params
):
    """An update's metrics: the episodes' returns and the system's episode metrics, the critic's
    explained variance, the gradient steps' stats averaged over the steps taken, and ``nonfinite``."""
    B, T = config.num_envs, config.env.episode_length
    mask = traj.obs.agent_mask
    taken = stats.pop("taken")
    n = runner.num_agents.astype(jnp.float32)
    episode_return = traj.team_reward.sum(0)  # (B,)
    per_episode = jax.vmap(system.episode_metrics, in_axes=(1, None), axis_size=B)(traj.info, runner.num_agents)
    # ratio_dev_first is float32 rounding only: the first minibatch of the first epoch re-evaluates
    # the sampling parameters
    metrics = {
        "update": runner.update + 1,
        "env_steps": (runner.update + 1) * B * T,
        "episode_return": episode_return.mean(),
        "episode_return_std": episode_return.std(),
        "return_per_agent": episode_return.mean() / n,
        **{k: v.mean() for k, v in per_episode.items()},
        "magnitude_mean": masked_mean(traj.record.magnitude, mask),
        "explained_variance": explained_variance(values, targets, mask),
        **{k: masked_mean(v, taken) for k, v in stats.items() if k != "ratio_dev"},
        "grad_steps": taken.sum(),
        "ratio_dev_first": stats["ratio_dev"][0, 0],
        "ratio_dev_max": jnp.where(taken, stats["ratio_dev"], 0.0).max(),
    }
    overflow = graph_overflow(traj.obs)  # (T, B): the lists the policy acted on
    if overflow is not None:
        metrics["graph_overflow"] = overflow.max(0).astype(jnp.float32).mean()
    finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(params)]))
    metrics["nonfinite"] = ~finite | ~jnp.isfinite(metrics["loss"])
    return metrics


def _update(config: TrainConfig, system: NetworkSystem, policy, loss, callback, runner: RunnerState, run_id=0):
    """One PPO update (steps 1-3 of the module docstring), then its metrics (and ``callback``)."""
    key, k_roll, k_perm = jax.random.split(runner.key, 3)
    traj = _rollout(config, system, policy, runner.params, k_roll, runner.num_agents)
    adv, targets, value_norm, values = _advantages(config, policy, runner.params, traj, runner.value_norm)
    perms = _schedule(config, k_perm)
    params, opt_state, stats = _train_epochs(
        config, loss, runner.params, runner.opt_state, (traj, adv, targets), value_norm, perms
    )
    metrics = _update_metrics(config, system, runner, traj, values, targets, stats, params)
    if callback is not None:
        jax.debug.callback(callback, run_id, metrics)
    new = runner.replace(params=params, opt_state=opt_state, value_norm=value_norm, key=key, update=runner.update + 1)
    return new, metrics


def _run(update, runner: RunnerState, num_updates: int, run_id=0, active=None):
    """``num_updates`` (static) updates in one ``lax.scan``. With ``active`` (a traced int), only
    the first ``active`` of them update; the rest pass the state through (``lax.cond`` runs one
    branch: they cost nothing) with zero metrics. So one compiled program serves a segment of
    any length up to ``num_updates``, e.g. a run's last one when its budget is not a multiple
    of ``checkpoint_every``."""
    if active is None:
        return jax.lax.scan(lambda r, _: update(r, run_id), runner, None, length=num_updates)

    def skip(r):
        return r, _zeros_like(jax.eval_shape(update, r, run_id)[1])

    def body(r, i):
        return jax.lax.cond(i < active, lambda r: update(r, run_id), skip, r)

    return jax.lax.scan(body, runner, jnp.arange(num_updates))


def make_trainer(
    config: TrainConfig, callback: Optional[Callable] = None, system: Optional[NetworkSystem] = None
) -> Trainer:
    """Build the pure pieces of a run. ``callback(run_id, update, metrics)``, if given, is called on
    the host once per update and run (``jax.debug.callback``), e.g. for a progress bar. ``system``
    (default: ``config.system`` from the registry) is the network system trained on."""
    check_cpu_scheduler("mad_gnn.ppo.make_trainer")
    system = config.network_system if system is None else system
    check_system(system)
    check_spec(system, config.env)  # the spec against the first observation, before the networks are built from it
    policy = make_policy(config.policy, system.spec(config.env))
    # the recurrences start from zero at each stored episode's first step (a constant of the program)
    resets = jnp.zeros((config.env.episode_length,), bool).at[0].set(True)
    loss = partial(_loss, config, policy, resets)
    update = partial(_update, config, system, policy, loss, callback)
    return Trainer(
        config=config,
        system=system,
        policy=policy,
        init=partial(_init, config, policy),
        rollout=partial(_rollout, config, system, policy),
        advantages=partial(_advantages, config, policy),
        schedule=partial(_schedule, config),
        loss=loss,
        update=update,
        run=partial(_run, update),
    )


def make_train(config: TrainConfig, callback: Optional[Callable] = None, system: Optional[NetworkSystem] = None):
    """PureJaxRL-style: a pure ``train(key, num_agents=None, run_id=0) -> (RunnerState, metrics)``
    covering the whole run; ``jax.jit(jax.vmap(train))(keys)`` sweeps seeds (and team sizes)."""
    check_cpu_scheduler("mad_gnn.ppo.make_train")
    trainer = make_trainer(config, callback, system)

    def train(key, num_agents=None, run_id=0):
        return trainer.run(trainer.init(key, num_agents), config.num_updates, run_id)

    return train
