"""How much of the return can the critic explain? A diagnostic of the advantages' quality.

``python -m experiments.research.critic [--run DIR] [--n 5] [--steps 400] [--critic-lr 3e-3 ...]``

Rolls out independent sets of ``num_envs`` episodes with one policy (the initial one, or the
latest checkpoint of ``--run``): ``--fit-rollouts`` to fit on, one held out. It then fits the critic alone, from its
initial (or the run's) parameters, to the Monte-Carlo discounted team returns of the first set
(targets that do not depend on the critic), with the trainer's Huber loss, value normaliser and
Adam, and prints the held-out explained variance as it fits. The baseline is the best function of
``t`` alone (the per-step mean return of the first set). If the critic cannot beat it, the
advantages carry little state information, whatever the number of critic steps.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mad_gnn.cli import prepare
from mad_gnn.cli.flags import add_config_flags, config_overrides
from mad_gnn.config import TrainConfig
from mad_gnn.loss import ValueNorm, explained_variance, gae, masked_mean
from mad_gnn.ppo import make_trainer
from mad_gnn.run import load_run


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None, help="a run directory: use its config and latest checkpoint")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--steps", type=int, default=400, help="critic Adam steps")
    ap.add_argument("--minibatch", type=int, default=16, help="episodes per critic step")
    ap.add_argument("--fit-rollouts", type=int, default=8, help="rollouts of num_envs episodes to fit on")
    ap.add_argument("--seed", type=int, default=0)
    add_config_flags(ap)
    args = ap.parse_args(argv)

    overrides = config_overrides(args)
    if args.run:
        config, vstate, step = load_run(args.run)
        config = config.replace(**overrides)
        print(f"policy of {args.run} (its first seed) at update {step}")
    else:
        config = TrainConfig(num_agents=args.n).replace(**overrides)
    trainer = make_trainer(config)
    params = (
        jax.tree.map(lambda x: x[0], vstate.params)
        if args.run
        else trainer.init(jax.random.PRNGKey(args.seed), args.n).params
    )
    num_agents = jnp.asarray(args.n, jnp.int32)
    k_held, *k_fit = jax.random.split(jax.random.PRNGKey(args.seed + 1), 1 + args.fit_rollouts)
    rollout = jax.jit(trainer.rollout)
    held = rollout(params, k_held, num_agents)
    fits = [rollout(params, k, num_agents) for k in k_fit]
    fit = jax.tree.map(lambda *x: jnp.concatenate(x, axis=1), *fits)  # (T, fit_rollouts * num_envs, ...)
    policy = trainer.policy
    values = jax.vmap(jax.vmap(policy.value, in_axes=(None, 0)), in_axes=(None, 0))  # (T, B, A)
    values_of = jax.jit(values)
    T = config.env.episode_length

    def mc_returns(traj):
        """Discounted team return-to-go per agent: GAE with lambda 1 and values 0."""
        return gae(traj.team_reward, jnp.zeros(traj.obs.agent_mask.shape), config.gamma, 1.0)[1]

    mask_f, mask_h = fit.obs.agent_mask, held.obs.agent_mask
    mc_f, mc_h = mc_returns(fit), mc_returns(held)
    # the best function of t alone: the per-step mean of the fitting set's returns
    per_t = jnp.stack([masked_mean(mc_f[t], mask_f[t]) for t in range(T)])
    ev_t = float(explained_variance(jnp.broadcast_to(per_t[:, None, None], mc_h.shape), mc_h, mask_h))
    print(f"held-out explained variance of the Monte-Carlo return by the best function of t alone: {ev_t:.3f}")

    critic = params["critic"]
    vn = ValueNorm.create().update(mc_f, mask_f, config.value_norm_beta)
    tx = optax.adam(config.critic_lr, eps=config.adam_eps)
    opt = tx.init(critic)

    def loss(c, obs, tgt, mask):
        pred = values({**params, "critic": c}, obs)
        return masked_mean(optax.huber_loss(pred, vn.normalize(tgt), delta=config.huber_delta), mask)

    @jax.jit
    def step(c, opt, idx, tgt):
        batch = jax.tree.map(lambda x: jnp.take(x, idx, axis=1), (fit.obs, tgt, mask_f))
        lval, g = jax.value_and_grad(loss)(c, *batch)
        upd, opt = tx.update(g, opt, c)
        return optax.apply_updates(c, upd), opt, lval

    def held_ev(c):
        v = values_of({**params, "critic": c}, held.obs)
        v = vn.denormalize(v) if config.value_norm else v
        return float(explained_variance(v, mc_h, mask_h))

    rng = np.random.default_rng(args.seed)
    print(f"{'critic steps':>12} {'EV held-out (MC return)':>24} {'fit loss':>9}")
    print(f"{0:12d} {held_ev(critic):24.3f}")
    B = config.num_envs * args.fit_rollouts
    for s in range(1, args.steps + 1):
        idx = jnp.asarray(rng.choice(B, args.minibatch, replace=False))
        critic, opt, lval = step(critic, opt, idx, mc_f)  # Monte-Carlo targets: no bootstrap drift
        if s % max(args.steps // 10, 1) == 0:
            print(f"{s:12d} {held_ev(critic):24.3f} {float(lval):9.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
