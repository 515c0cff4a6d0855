"""Is there a learning signal in the PPO gradient? Signal-to-noise of its estimates.

``python -m experiments.research.gradient [--batches 8] [--shared-reward false ...]``

At the initial parameters of a config, over ``--batches`` independent rollouts of ``num_envs``
episodes (advantages exactly as the trainer computes them), it reports:

* **direction**: the policy-gradient estimate of ``d J / d s`` for a shift of the Gaussian mean,
  ``mu += s * g(x)``, along three directions ``g`` known to improve the return (toward the goal,
  against the velocity, and the PD rule ``5 (g - p) - 2 v``; ``experiments.research.direction``
  measures what they are worth). The estimate of one batch is the mean of
  ``A * (y - mu) / sigma^2 . g(x)`` over agents and steps; its mean over batches divided by its std
  is the signal-to-noise ratio of one update's gradient along ``g``.
* **magnitude**: for a uniform scale of M (``log M += c``, exact through the SSM's output layers),
  the derivative of the PPO surrogate and of the entropy bonus per batch, beside the true
  ``d J / d log M`` from common-random-number finite differences of the return.

Writes ``experiments/results/probe_gradient.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from experiments.common import write_json
from mad_gnn.cli import prepare
from mad_gnn.cli.flags import add_config_flags, config_overrides
from mad_gnn.config import TrainConfig
from mad_gnn.evaluate import make_rollout
from mad_gnn.ppo import make_trainer

GOOD_DIRECTIONS = {"toward the goal": (1.0, 0.0), "against the velocity": (0.0, 1.0), "PD 5 (g - p) - 2 v": (5.0, 2.0)}


def scale_magnitude(params, c):
    """Parameters whose magnitude is ``exp(c)`` times the given one's (below ``m_max``): the SSM's
    output is linear in its last layer and its skip, so scaling both scales M exactly."""
    mag = params["actor"]["magnitude"]
    ssm = {**mag["ssm"], **{k: {"kernel": mag["ssm"][k]["kernel"] * jnp.exp(c)} for k in ("nn3", "skip")}}
    return {**params, "actor": {**params["actor"], "magnitude": {**mag, "ssm": ssm}}}


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--fd-episodes", type=int, default=2048, help="episodes of the finite-difference dJ/dlogM")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    add_config_flags(ap)
    args = ap.parse_args(argv)
    overrides = config_overrides(args)
    config = TrainConfig(num_agents=args.n).replace(**overrides)
    trainer = make_trainer(config)
    state = trainer.init(jax.random.PRNGKey(args.seed), args.n)
    params, n = state.params, jnp.asarray(args.n, jnp.int32)
    has_magnitude = trainer.policy.parts.magnitude is not None

    @jax.jit
    def batch_estimates(key):
        traj = trainer.rollout(params, key, n)
        adv, targets, vn, _ = trainer.advantages(params, traj, state.value_norm)
        rec, obs, mask = traj.record, traj.obs, traj.obs.agent_mask
        sigma2 = jnp.exp(2 * params["actor"]["direction"]["log_std"])
        y = rec.mean + jnp.sqrt(sigma2) * rec.noise
        score = (y - rec.mean) / sigma2
        rel, vel = obs.agent_obs[..., 4:6], obs.agent_obs[..., 0:2]
        out = {
            name: jnp.sum(jnp.where(mask, adv * jnp.sum(score * (a * rel - b * vel), -1), 0.0)) / mask.sum()
            for name, (a, b) in GOOD_DIRECTIONS.items()
        }
        if has_magnitude:

            def surrogate_and_entropy(c):
                _, stats = trainer.loss(scale_magnitude(params, c), (traj, adv, targets), vn)
                return stats["pg_loss"], stats["entropy"]

            d_pg, d_ent = jax.jacfwd(surrogate_and_entropy)(0.0)
            out.update({"d_pg_loss_d_log_m": d_pg, "d_entropy_d_log_m": d_ent})
        return out

    keys = jax.random.split(jax.random.PRNGKey(args.seed + 100), args.batches)
    per_batch = [jax.device_get(batch_estimates(k)) for k in keys]
    stats = {}
    for name in per_batch[0]:
        v = np.array([float(b[name]) for b in per_batch])
        stats[name] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)), "snr": float(v.mean() / v.std(ddof=1))}

    if has_magnitude:  # the true d J / d log M by common random numbers
        episode = make_rollout(config, config.env.max_agents, deterministic=False)
        ret = jax.jit(
            jax.vmap(lambda k, c: episode(scale_magnitude(params, c), k, n)["team_return"], in_axes=(0, None))
        )
        fd_keys = jax.random.split(jax.random.PRNGKey(args.seed + 7), args.fd_episodes)
        h = 0.1
        diff = np.asarray(ret(fd_keys, h)) - np.asarray(ret(fd_keys, -h))
        stats["true_d_return_d_log_m"] = {
            "mean": float(diff.mean() / (2 * h)),
            "sem": float(diff.std() / (2 * h) / np.sqrt(len(diff))),
        }

    print(
        f"{config.variant} at N={args.n}, initial parameters, {args.batches} batches of {config.num_envs} episodes"
        f"{', ' + str(overrides) if overrides else ''}"
    )
    for name, s in stats.items():
        if "snr" in s:
            print(f"  {name:<28} mean {s['mean']:+.4f}  std {s['std']:.4f}  SNR per batch {s['snr']:+.2f}")
        else:
            print(f"  {name:<28} {s['mean']:+.2f} +- {s['sem']:.2f} (team return per unit log M)")
    path = write_json(
        "probe_gradient",
        {"config": config.to_flat(), "overrides": overrides, "n": args.n, "batches": args.batches, "stats": stats},
        args.out,
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
