"""The PPO objective (Schulman et al. 2017) of one minibatch, and what it is computed from: the
clipped surrogate, the critic's Huber loss on normalised returns, the entropy bonus; generalised
advantage estimation and MAPPO's value normalisation. Pure functions of arrays ``(T, B, A)`` with a
mask of the real agents (padded agents add nothing)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import struct

# value normalisation (MAPPO's ValueNorm: debiased running mean and variance of the returns)


@struct.dataclass
class ValueNorm:
    mean: jax.Array
    mean_sq: jax.Array
    debias: jax.Array

    @classmethod
    def create(cls):
        z = jnp.zeros((), jnp.float32)
        return cls(mean=z, mean_sq=z, debias=z)

    def stats(self):
        d = jnp.maximum(self.debias, 1e-5)
        mean = self.mean / d
        var = jnp.maximum(self.mean_sq / d - mean**2, 1e-2)
        return mean, jnp.sqrt(var)

    def update(self, x, mask, beta):
        w = mask.astype(x.dtype)
        n = jnp.maximum(w.sum(), 1.0)
        batch_mean = (x * w).sum() / n
        batch_sq = (x * x * w).sum() / n
        return ValueNorm(
            mean=beta * self.mean + (1 - beta) * batch_mean,
            mean_sq=beta * self.mean_sq + (1 - beta) * batch_sq,
            debias=beta * self.debias + (1 - beta),
        )

    def normalize(self, x):
        mean, std = self.stats()
        return (x - mean) / std

    def denormalize(self, x):
        mean, std = self.stats()
        return x * std + mean


def masked_mean(x, mask):
    w = jnp.broadcast_to(mask, x.shape).astype(x.dtype)
    return (x * w).sum() / jnp.maximum(w.sum(), 1.0)


def explained_variance(pred, target, mask):
    """``1 - Var(target - pred) / Var(target)`` over the real agents (1: perfect, 0: the mean)."""
    res, tgt = target - pred, target - masked_mean(target, mask)
    var_res = masked_mean((res - masked_mean(res, mask)) ** 2, mask)
    return 1.0 - var_res / jnp.maximum(masked_mean(tgt**2, mask), 1e-8)


def gae(team_reward, values, gamma, lam):
    """Generalised advantage estimation over one episode per column; the last step is terminal.

    team_reward: (T, B) shared by all agents (or (T, B, A), one reward per agent); values: (T, B, A).
    Returns (advantages, returns).
    """
    r = team_reward[..., None] if team_reward.ndim == values.ndim - 1 else team_reward
    next_values = jnp.concatenate([values[1:], jnp.zeros_like(values[:1])], axis=0)
    deltas = r + gamma * next_values - values

    def body(acc, delta):
        acc = delta + gamma * lam * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(values[0]), deltas, reverse=True)
    return adv, adv + values


@struct.dataclass
class LossCoefficients:
    """The constants of the PPO objective (``TrainConfig``'s of the same names)."""

    clip_eps: float = struct.field(pytree_node=False, default=0.2)
    vf_coef: float = struct.field(pytree_node=False, default=1.0)
    ent_coef: float = struct.field(pytree_node=False, default=0.01)
    huber_delta: float = struct.field(pytree_node=False, default=10.0)


def ppo_loss(logp, old_logp, adv, v_pred, v_target, entropy, mask, c: LossCoefficients):
    """``(loss, stats)``: ``pg_loss + vf_coef v_loss - ent_coef entropy`` over the real agents (``mask``).

    ``pg_loss = -mean min(r adv, clip(r, 1 - clip_eps, 1 + clip_eps) adv)`` with ``r = exp(logp -
    old_logp)``; ``v_loss`` the Huber loss (``huber_delta``) of ``v_pred`` against ``v_target``;
    ``entropy`` the bonus per agent. ``stats``: the three terms, the approximate KL ``mean((r - 1) -
    log r)`` (non-negative, Schulman's k3), the share of clipped ratios and the largest ``|r - 1|``."""
    log_ratio = logp - old_logp
    ratio = jnp.exp(log_ratio)
    pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - c.clip_eps, 1 + c.clip_eps) * adv)
    pg_loss = masked_mean(pg, mask)
    v_loss = masked_mean(optax.huber_loss(v_pred, v_target, delta=c.huber_delta), mask)
    ent = masked_mean(entropy, mask)
    loss = pg_loss + c.vf_coef * v_loss - c.ent_coef * ent
    stats = {
        "pg_loss": pg_loss,
        "v_loss": v_loss,
        "entropy": ent,
        "approx_kl": masked_mean((ratio - 1) - log_ratio, mask),
        "clip_frac": masked_mean((jnp.abs(ratio - 1) > c.clip_eps).astype(jnp.float32), mask),
        "ratio_dev": jnp.max(jnp.where(mask, jnp.abs(ratio - 1), 0.0)),
    }
    return loss, stats
