"""The PPO objective of one minibatch (``mad_gnn.loss.ppo_loss``) against the formulas written out
in float64 numpy: the clipped surrogate takes the pessimistic side of the clip, the padded agents
count for nothing, and at equal log-probabilities the loss is the advantage-weighted mean."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from mad_gnn.loss import LossCoefficients, ppo_loss

C = LossCoefficients(clip_eps=0.2, vf_coef=0.5, ent_coef=0.01, huber_delta=1.0)
loss_fn = jax.jit(ppo_loss, static_argnums=7)


def reference(logp, old, adv, v_pred, v_target, ent, mask, c):
    m = mask.astype(np.float64)
    mean = lambda x: (x * m).sum() / max(m.sum(), 1.0)  # noqa: E731
    r = np.exp(logp - old)
    pg = -np.minimum(r * adv, np.clip(r, 1 - c.clip_eps, 1 + c.clip_eps) * adv)
    d = np.abs(v_pred - v_target)
    huber = np.where(d <= c.huber_delta, 0.5 * d**2, c.huber_delta * (d - 0.5 * c.huber_delta))
    return mean(pg) + c.vf_coef * mean(huber) - c.ent_coef * mean(ent), mean((r - 1) - np.log(r))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_the_loss_is_the_formula(seed):
    rng = np.random.default_rng(seed)
    shape = (3, 4, 5)
    logp, old = rng.normal(size=shape) * 0.3, rng.normal(size=shape) * 0.3
    adv, v_pred, v_target, ent = (rng.normal(size=shape) * 2 for _ in range(4))
    mask = rng.random(shape) < 0.7
    args = [jnp.asarray(x, jnp.float32) for x in (logp, old, adv, v_pred, v_target, ent)]
    loss, stats = loss_fn(*args, jnp.asarray(mask), C)
    want, kl = reference(logp, old, adv, v_pred, v_target, ent, mask, C)
    np.testing.assert_allclose(float(loss), want, rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(float(stats["approx_kl"]), kl, rtol=2e-4, atol=1e-6)
    assert float(stats["approx_kl"]) >= 0.0


def test_padded_agents_count_for_nothing_and_equal_logps_weigh_the_advantage():
    shape = (2, 3, 4)
    rng = np.random.default_rng(0)
    adv = jnp.asarray(rng.normal(size=shape), jnp.float32)
    zeros = jnp.zeros(shape)
    mask = jnp.asarray(rng.random(shape) < 0.5)
    loss, stats = loss_fn(zeros, zeros, adv, zeros, zeros, zeros, mask, C)
    np.testing.assert_allclose(float(loss), -float((adv * mask).sum() / mask.sum()), rtol=1e-6)
    assert float(stats["clip_frac"]) == 0.0 and float(stats["ratio_dev"]) == 0.0
    garbage = jnp.where(mask, 0.0, 1e3)  # anything in the padded slots
    loss2, _ = loss_fn(garbage, -garbage, jnp.where(mask, adv, 7.0), garbage, -garbage, garbage, mask, C)
    assert float(loss2) == float(loss)


def test_the_clip_takes_the_pessimistic_side():
    """A ratio past 1 + eps with a positive advantage earns no more than the clip; with a negative
    advantage it pays in full."""
    one = jnp.ones((1, 1, 1))
    mask = jnp.ones((1, 1, 1), bool)
    z = jnp.zeros((1, 1, 1))
    for log_r, a, want in (
        (np.log(1.5), 1.0, -1.2),
        (np.log(1.5), -1.0, 1.5),
        (np.log(0.5), -1.0, 0.8),
        (np.log(0.5), 1.0, -0.5),
    ):
        loss, stats = loss_fn(one * log_r, z, one * a, z, z, z, mask, C)
        np.testing.assert_allclose(float(loss), want, rtol=1e-6)
        assert float(stats["clip_frac"]) == 1.0
