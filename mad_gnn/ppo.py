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
from mad_gnn.rollout import Transition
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
    env_params = config.env
    policy = make_policy(config.policy, system.spec(env_params))
    B, T = config.num_envs, env_params.episode_length
    MB = config.minibatch_envs

    def init(key, num_agents=None):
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

    def rollout(params, key, num_agents):
        return run_episode(system, env_params, policy, params, key, num_agents, num_envs=B)[0]

    values_of = jax.vmap(jax.vmap(policy.value, in_axes=(None, 0)), in_axes=(None, 0))  # (T, B, A)
    coefficients = LossCoefficients(
        clip_eps=config.clip_eps, vf_coef=config.vf_coef, ent_coef=config.ent_coef, huber_delta=config.huber_delta
    )
    resets = jnp.zeros((T,), bool).at[0].set(True)

    def evaluate_batch(params, obs, record):
        """log pi and entropy of stored actions, (T, B, A), re-running the recurrences."""
        evaluate = partial(policy.evaluate_sequence, entropy_kind=config.entropy_bonus)
        return jax.vmap(evaluate, in_axes=(None, 1, 1, None), out_axes=1)(params, obs, record, resets)

    def loss_fn(params, batch, value_norm):
        traj, adv, targets = batch
        logp, entropy = evaluate_batch(params, traj.obs, traj.record)
        v_pred = values_of(params, traj.obs)  # normalised predictions when value_norm is on
        v_target = value_norm.normalize(targets) if config.value_norm else targets
        return ppo_loss(logp, traj.record.log_prob, adv, v_pred, v_target, entropy, traj.obs.agent_mask, coefficients)

    def advantages(params, traj: Transition, value_norm: ValueNorm):
        """``(adv, targets, value_norm, values)`` of a rollout, each (T, B, A) but the norm.

        Every real agent is credited with the team reward (``shared_reward``) or its own; the
        value normaliser and the advantage normalisation see only real agents, and padded slots
        get advantage 0, so they add nothing to the loss. ``values`` are the critic's estimates
        before it has trained on these episodes (for the held-out explained variance)."""
        mask = traj.obs.agent_mask
        v = values_of(params, traj.obs)
        v = value_norm.denormalize(v) if config.value_norm else v
        reward = traj.team_reward if config.shared_reward else traj.reward
        adv, targets = gae(reward, v, config.gamma, config.gae_lambda)
        new_norm = value_norm.update(targets, mask, config.value_norm_beta) if config.value_norm else value_norm
        if config.normalize_advantages:
            mu = masked_mean(adv, mask)
            sd = jnp.sqrt(masked_mean((adv - mu) ** 2, mask))
            adv = (adv - mu) / (sd + 1e-8)
        return jnp.where(mask, adv, 0.0), targets, new_norm, v

    def schedule(key):
        """Minibatches of whole episodes, (update_epochs, num_minibatches, minibatch_envs): each
        epoch is a fresh permutation, so every episode is used exactly once per epoch."""
        perms = jax.vmap(lambda k: jax.random.permutation(k, B))(jax.random.split(key, config.update_epochs))
        return perms.reshape(config.update_epochs, config.num_minibatches, MB)

    def update(runner: RunnerState, run_id=0):
        params = runner.params
        key, k_roll, k_perm = jax.random.split(runner.key, 3)
        traj = rollout(params, k_roll, runner.num_agents)
        mask = traj.obs.agent_mask
        adv, targets, value_norm, v = advantages(params, traj, runner.value_norm)

        tx = _optimizer(config, params)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

        def grad_step(params, opt_state, idx):
            batch = jax.tree.map(lambda x: jnp.take(x, idx, axis=1), (traj, adv, targets))
            (loss, stats), grads = grad_fn(params, batch, value_norm)
            # KL early stop (as Stable-Baselines3): a step whose pre-step KL is already past
            # 1.5 x target_kl is not applied, and the update's remaining steps are skipped
            updates, new_opt = tx.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            stats = {**stats, "loss": loss, "grad_norm": optax.tree.norm(grads)}
            if config.target_kl <= 0:
                return new_params, new_opt, jnp.asarray(False), {**stats, "taken": jnp.asarray(True)}
            stop = stats["approx_kl"] > 1.5 * config.target_kl
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(stop, b, a), new, old)
            return keep(new_params, params), keep(new_opt, opt_state), stop, {**stats, "taken": ~stop}

        def skipped_stats(params, opt_state, idx):
            return _zeros_like(jax.eval_shape(grad_step, params, opt_state, idx)[3])

        def minibatch(carry, idx):
            params, opt_state, stopped = carry
            if config.target_kl <= 0:
                params, opt_state, _, stats = grad_step(params, opt_state, idx)
                return (params, opt_state, stopped), stats
            # lax.cond runs one branch: on CPU/GPU the skipped steps cost nothing (under vmap both run)
            params, opt_state, stop, stats = jax.lax.cond(
                stopped,
                lambda p, o, i: (p, o, jnp.asarray(True), skipped_stats(p, o, i)),
                grad_step,
                params,
                opt_state,
                idx,
            )
            return (params, opt_state, stopped | stop), stats

        def epoch(carry, perm):
            return jax.lax.scan(minibatch, carry, perm)

        (params, opt_state, _), stats = jax.lax.scan(
            epoch, (params, runner.opt_state, jnp.asarray(False)), schedule(k_perm)
        )
        taken = stats.pop("taken")
        n = runner.num_agents.astype(jnp.float32)
        episode_return = traj.team_reward.sum(0)  # (B,)
        per_episode = jax.vmap(system.episode_metrics, in_axes=(1, None), axis_size=B)(traj.info, runner.num_agents)
        metrics = {
            "update": runner.update + 1,
            "env_steps": (runner.update + 1) * B * T,
            "episode_return": episode_return.mean(),
            "episode_return_std": episode_return.std(),
            "return_per_agent": episode_return.mean() / n,
            **{k: v.mean() for k, v in per_episode.items()},
            "magnitude_mean": masked_mean(traj.record.magnitude, mask),
            "explained_variance": explained_variance(v, targets, mask),
            **{k: masked_mean(v, taken) for k, v in stats.items() if k != "ratio_dev"},
            "grad_steps": taken.sum(),
            "ratio_dev_first": stats["ratio_dev"][
                0, 0
            ],  # float32 rounding only: the first minibatch of the first epoch re-evaluates the sampling parameters
            "ratio_dev_max": jnp.where(taken, stats["ratio_dev"], 0.0).max(),
        }
        finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(params)]))
        metrics["nonfinite"] = ~finite | ~jnp.isfinite(metrics["loss"])
        if callback is not None:
            jax.debug.callback(callback, run_id, metrics)
        new = runner.replace(
            params=params, opt_state=opt_state, value_norm=value_norm, key=key, update=runner.update + 1
        )
        return new, metrics

    def run(runner: RunnerState, num_updates: int, run_id=0, active=None):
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

    return Trainer(
        config=config,
        system=system,
        policy=policy,
        init=init,
        rollout=rollout,
        advantages=advantages,
        schedule=schedule,
        loss=loss_fn,
        update=update,
        run=run,
    )


def make_train(config: TrainConfig, callback: Optional[Callable] = None, system: Optional[NetworkSystem] = None):
    """PureJaxRL-style: a pure ``train(key, num_agents=None, run_id=0) -> (RunnerState, metrics)``
    covering the whole run; ``jax.jit(jax.vmap(train))(keys)`` sweeps seeds (and team sizes)."""
    check_cpu_scheduler("mad_gnn.ppo.make_train")
    trainer = make_trainer(config, callback, system)

    def train(key, num_agents=None, run_id=0):
        return trainer.run(trainer.init(key, num_agents), config.num_updates, run_id)

    return train
