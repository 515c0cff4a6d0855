"""The action distributions of the policies: sampling, log-probabilities by change of variables,
entropies and the bounded mean, one object per way of turning a Gaussian sample into an action.

Paper, Methodology and "Practical Implementation with PPO". The direction network gives a Gaussian
``y ~ N(mu, diag sigma^2)`` per agent; a distribution turns the actor's ``StepOutput`` (``mean``,
``log_std``, ``magnitude`` M, ``u_base``) and a standard normal draw into an action:

* ``MADAction``: ``u = u_base + M tanh(y)`` (eq. ``policy_param``), the MAD policies';
* ``TanhGaussianAction``: ``u = tanh(y)``, the MAD action with ``u_base = 0`` and ``M = 1``;
* ``GaussianAction``: ``u = y``, unbounded (the original InforMARL's action).

Log-probability of a MAD action, with ``D = (u - u_base)/M`` and ``y = atanh(D)``:

    log pi(u) = log N(y; mu, sigma) - m log M - sum_k log(1 - tanh^2 y_k),
    log(1 - tanh^2 y) = 2 (log 2 - y - softplus(-2 y))     (numerically stable form).

Re-evaluation under new parameters reconstructs ``D_new = D_old * (M_old / M_new)`` from the stored
record rather than forming ``u - u_base`` (no cancellation), clips it strictly inside (-1, 1) and
inverts tanh stably. The sampled log-probability is computed by the *same* function (with
``M_new = M_old``), so at identical parameters the PPO ratio is 1 up to float32 rounding.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)

# "gaussian": H(y); "action": H(y) + log|det du/dy| at the stored action, as the original implementation
# (its gradient holds u fixed while M moves, which biases it in M); "action_reparam": the same entropy
# with y re-drawn from the stored noise, unbiased (mad_action_entropy)
ENTROPIES = ("gaussian", "action", "action_reparam")


@struct.dataclass
class ActionRecord:
    """What a rollout stores per step (all per agent, one environment).

    ``action`` u (A, m); ``log_prob`` (A,); ``u_base`` (A, m); ``magnitude`` M (A,); ``direction``
    D = tanh(y) (A, m) (for an unsquashed action, the action itself); ``entropy`` (A,) of the
    Gaussian over y; ``mean`` mu (A, m); ``noise`` eps (A, m), the standard normal draw behind
    ``y = mu + sigma * eps`` (zero for deterministic actions), which reparameterised estimators
    re-use under new parameters. Rows of padded agents are zero.
    """

    action: jax.Array
    log_prob: jax.Array
    u_base: jax.Array
    magnitude: jax.Array
    direction: jax.Array
    entropy: jax.Array
    mean: jax.Array
    noise: jax.Array


# --------------------------------------------------------------------------------------------
# the formulas


def gaussian_log_prob(y, mean, log_std):
    """``sum_k log N(y_k; mean_k, exp(log_std_k)^2)`` over the last axis."""
    z = (y - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - _HALF_LOG_2PI, axis=-1)


def gaussian_entropy(log_std, batch_shape):
    """Entropy of ``N(., diag exp(2 log_std))`` broadcast to ``batch_shape``."""
    return jnp.broadcast_to(jnp.sum(log_std + 0.5 + _HALF_LOG_2PI), batch_shape)


def log1m_tanh_sq(y):
    """``log(1 - tanh(y)^2) = 2 (log 2 - y - softplus(-2 y))``, stable for all y."""
    return 2.0 * (math.log(2.0) - y - jax.nn.softplus(-2.0 * y))


def stable_atanh(d):
    return 0.5 * (jnp.log1p(d) - jnp.log1p(-d))


def tanh_log_prob(mean, log_std, direction, direction_clip: float = 1e-6):
    """``log pi(D)`` of ``D = tanh(y)``, ``y ~ N(mean, sigma^2)``: ``log N(y) - sum log(1 - tanh^2 y)``
    with ``y = atanh(clip(D))``; ``D`` is clipped to ``+-(1 - direction_clip)`` so saturated samples
    stay finite."""
    lim = 1.0 - direction_clip
    y = stable_atanh(jnp.clip(direction, -lim, lim))
    return gaussian_log_prob(y, mean, log_std) - jnp.sum(log1m_tanh_sq(y), axis=-1)


def mad_log_prob(mean, log_std, direction, magnitude, eps: float = 1e-6, direction_clip: float = 1e-6):
    """``log pi(u)`` of a MAD action from its direction ``D`` and magnitude ``M`` (PPO section).

    ``log N(y) - m log(M + eps) - sum log(1 - tanh^2 y)`` with ``y = atanh(clip(D))``
    (``tanh_log_prob`` less the log-scale of ``u = u_base + M D``).
    """
    return tanh_log_prob(mean, log_std, direction, direction_clip) - direction.shape[-1] * jnp.log(magnitude + eps)


def mad_log_det_jacobian(direction, magnitude, eps: float = 1e-6, direction_clip: float = 1e-6):
    """``log |det du/dy| = m log(M + eps) + sum log(1 - tanh^2 y)`` of ``u = u_base + M tanh(y)``.

    Added to the Gaussian's entropy it gives a one-sample estimate of the entropy of ``u``
    (``H(u) = H(y) + E log|det du/dy|``), the original implementation's entropy bonus. ``D`` is
    clipped as in ``mad_log_prob``, so the two stay consistent: ``log pi(u) = log N(y) - this``.
    """
    lim = 1.0 - direction_clip
    y = stable_atanh(jnp.clip(direction, -lim, lim))
    return direction.shape[-1] * jnp.log(magnitude + eps) + jnp.sum(log1m_tanh_sq(y), axis=-1)


def mad_action_entropy(mean, log_std, noise, magnitude, eps: float = 1e-6):
    """Reparameterised one-sample estimate of the entropy of ``u = u_base + M tanh(y)``.

    ``H(u) = H(y) + E_y[log |det du/dy|] = H(y) + m log M + E_eps[sum_k log(1 - tanh^2 y_k)]`` with
    ``y = mean + exp(log_std) * noise``, ``noise ~ N(0, I)`` drawn once (at sampling) and held fixed.
    Its value equals ``gaussian_entropy + mad_log_det_jacobian`` at the sample, and its gradient is
    an unbiased estimate of ``grad H(u)``: exactly ``m / (M + eps)`` in M (``H`` depends on M only
    through ``m log M``), and the saturation penalty of the tanh in ``mean`` and ``log_std``.
    """
    y = mean + jnp.exp(log_std) * noise
    m = mean.shape[-1]
    return (
        gaussian_entropy(log_std, mean.shape[:-1]) + m * jnp.log(magnitude + eps) + jnp.sum(log1m_tanh_sq(y), axis=-1)
    )


def reconstruct_direction(direction_old, magnitude_old, magnitude_new, u_base_old=None, u_base_new=None):
    """``D_new = (u - u_base_new) / M_new`` from the stored record without forming ``u - u_base``.

    ``D_new = D_old * (M_old / M_new)`` (+ ``(u_base_old - u_base_new) / M_new`` when the base
    controller changed, i.e. learnable K_p). Where ``M_new == 0`` the action carries no direction
    information and ``D_old`` is kept. At identical parameters ``M_old / M_new == 1`` exactly, so
    ``D_new == D_old`` bit for bit.
    """
    pos = magnitude_new > 0
    safe = jnp.where(pos, magnitude_new, 1.0)
    d = direction_old * jnp.where(pos, magnitude_old / safe, 1.0)[..., None]
    if u_base_old is not None and u_base_new is not None:
        d = d + jnp.where(pos, 1.0 / safe, 0.0)[..., None] * (u_base_old - u_base_new)
    return d


def check_entropy_kind(kind: str) -> None:
    if kind not in ENTROPIES:
        raise ValueError(f"entropy kind must be one of {ENTROPIES}, got {kind!r}")


# --------------------------------------------------------------------------------------------
# the distributions: sample(out, noise) -> (action, direction); log_prob(out, record) -> (A,);
# entropy(out, record, kind) -> (A,); bound_mean(raw) -> the Gaussian mean the head gives


@dataclasses.dataclass(frozen=True)
class GaussianAction:
    """``u = y``: the Gaussian sample itself, unbounded; all three entropies are the Gaussian's."""

    def bound_mean(self, raw):
        return raw

    def sample(self, out, noise):
        y = out.mean + jnp.exp(out.log_std) * noise
        return y, y

    def log_prob(self, out, record):
        return gaussian_log_prob(record.action, out.mean, out.log_std)

    def entropy(self, out, record, kind: str = "gaussian"):
        check_entropy_kind(kind)
        return gaussian_entropy(out.log_std, out.mean.shape[:-1])


@dataclasses.dataclass(frozen=True)
class TanhGaussianAction:
    """``u = D = tanh(y)``: the MAD action with ``u_base = 0`` and ``M = 1`` exactly (no ``eps``
    inside ``log M``).

    ``direction_clip``: a stored direction is clipped to ``+-(1 - direction_clip)`` before atanh.
    ``bound``: the Gaussian mean is ``c tanh(raw / c)`` with ``c = atanh(1 - direction_clip)``, the
    largest ``y`` the clip resolves, so it cannot drift deep into a saturated tail
    (docs/design_choices.md, "Bounded Gaussian mean"). Near zero it is the identity (to ``raw^3 / 3c^2``).
    """

    direction_clip: float = 1e-3
    bound: bool = True

    def bound_mean(self, raw):
        if not self.bound:
            return raw
        c = math.atanh(1.0 - self.direction_clip)
        return c * jnp.tanh(raw / c)

    def sample(self, out, noise):
        d = jnp.tanh(out.mean + jnp.exp(out.log_std) * noise)
        return d, d

    def direction(self, out, record):
        """The stored action's direction under the new outputs: the stored one (``M = 1``)."""
        return record.direction

    def eps(self) -> float:
        return 0.0

    def log_prob(self, out, record):
        return tanh_log_prob(out.mean, out.log_std, record.direction, self.direction_clip)

    def entropy(self, out, record, kind: str = "gaussian"):
        """``"gaussian"``: of the pre-squash ``y`` (its gradient on ``log sigma`` is constant);
        ``"action"``: of ``u`` at the stored action (the Gaussian's plus ``mad_log_det_jacobian``,
        the original implementation's, biased in M); ``"action_reparam"``: of ``u`` by
        ``mad_action_entropy`` with the stored noise (unbiased)."""
        check_entropy_kind(kind)
        if kind == "action":
            return gaussian_entropy(out.log_std, out.mean.shape[:-1]) + mad_log_det_jacobian(
                self.direction(out, record), out.magnitude, self.eps(), self.direction_clip
            )
        if kind == "action_reparam":
            return mad_action_entropy(out.mean, out.log_std, record.noise, out.magnitude, self.eps())
        return gaussian_entropy(out.log_std, out.mean.shape[:-1])


@dataclasses.dataclass(frozen=True)
class MADAction(TanhGaussianAction):
    """``u = u_base + M tanh(y)`` (eq. ``policy_param``). ``eps`` only enters ``log(M + eps)``;
    ``rebase``: the base controller's gain is learnt, so a re-evaluated direction is rebased on the
    new ``u_base`` as well as rescaled by the new magnitude (``reconstruct_direction``)."""

    magnitude_eps: float = 1e-6
    rebase: bool = False

    def sample(self, out, noise):
        _, d = super().sample(out, noise)
        return out.u_base + out.magnitude[:, None] * d, d

    def direction(self, out, record):
        """``D_new = D_old M_old / M_new`` (+ the base controller's change where it is learnt)."""
        return reconstruct_direction(
            record.direction,
            record.magnitude,
            out.magnitude,
            record.u_base if self.rebase else None,
            out.u_base if self.rebase else None,
        )

    def eps(self) -> float:
        return self.magnitude_eps

    def log_prob(self, out, record):
        return mad_log_prob(
            out.mean, out.log_std, self.direction(out, record), out.magnitude, self.magnitude_eps, self.direction_clip
        )
