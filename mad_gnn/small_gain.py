"""The small-gain certificate: which model errors a magnitude of prescribed gain provably survives.

Corollary 1 keeps the closed loop stable for any parameters when the nominal model is exact: the
reconstructed disturbance ``w_t = x_t - f_nom(x_{t-1}, u_{t-1})`` is then the plant's own
disturbance, whatever the policy does. When the plant departs from the model, ``w`` also carries
the model's error along the trajectory, and so depends on the policy's correction ``v = u -
u_base = |M(w)| tanh(y)``: a feedback loop ``w -> M -> v -> plant -> w``. Its two gains:

* the policy's, ``||v||_2 <= sqrt(m) gamma ||w||_2`` (``|tanh(y)|_2 <= sqrt(m)`` per agent, ``gamma``
  the magnitude's l2 gain: ``PolicyConfig.magnitude_gain`` prescribes it, ``Policy.magnitude_gain_bound``
  bounds it for any parameters);
* the plant's, ``g``: the l2 gain from ``v`` to ``w`` through the plant closed by the base controller
  (``loop_gain``), zero when the model is exact, growing with the model's error.

Small-gain theorem: if ``sqrt(m) gamma g < 1``, then ``||w||_2 <= beta / (1 - sqrt(m) gamma g)``, with
``beta`` the l2 norm of ``w`` under the base controller alone, for *any* direction: the policy
cannot destabilise a plant the base controller stabilises. That holds where ``beta`` is finite,
i.e. where the base controller alone brings the model's error to zero (a wrong mass or damping at
a rest point); a fault that moves the equilibrium (a tripped line, a load step) leaves a constant
residual instead, the case of the magnitude's internal model (``PolicyConfig.washout``).

``loop_gain`` measures ``g`` as the largest singular value of the plant's linearisation about the
state the base controller settles to, by power iteration on ``J^T J`` (``jax.linearize`` and
``jax.linear_transpose``) over a finite horizon: exact in the limit for a linear plant, a
small-signal gain for a nonlinear one. ``certificate`` evaluates the condition and
``largest_certified`` the largest model error it certifies over a family of plants.
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np


def _settle(system, params, state, key, steps: int):
    """The state after ``steps`` steps of the plant under its base controller alone."""

    def body(s, k):
        _, s, *_ = system.step(k, s, system.base_controller(s, params), params)
        return s, None

    state, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
    return state


def loop_gain(
    system,
    params,
    key: jax.Array,
    num_agents: int,
    horizon: int = 200,
    settle: Optional[int] = None,
    iters: int = 40,
) -> dict:
    """The l2 gain ``g`` from ``v`` (added to the base controller's action) to the reconstructed
    disturbance ``w``, through the plant ``system.step`` at ``params`` closed by the base controller.

    The plant starts at ``system.reset(key, params, num_agents)`` and runs ``settle`` steps under the
    base controller (default ``max(100, 4 T)``, the conformance check's horizon); from there, the map
    ``v_{0:H} -> w_{1:H}`` over ``horizon`` steps is linearised and its largest singular value found by
    ``iters`` power iterations (a lower bound that converges to it).

    Returns ``{"gain", "residual"}``: ``residual`` is the rms of ``|w_t|`` over the last quarter of the
    horizon with ``v = 0`` -- near zero where the base controller alone takes the model's error to zero,
    which the certificate needs.
    """
    k_reset, k_settle, k_run, k_power = jax.random.split(key, 4)
    spec = system.spec(params)
    _, state = system.reset(k_reset, params, num_agents)
    if settle is None:
        settle = max(100, 4 * int(spec.episode_length))
    state = _settle(system, params, state, k_settle, settle)
    step_keys = jax.random.split(k_run, horizon)

    def disturbances(v):
        def body(s, inp):
            k, v_t = inp
            obs, s, *_ = system.step(k, s, system.base_controller(s, params) + v_t, params)
            return s, obs.disturbance * obs.agent_mask[:, None]

        return jax.lax.scan(body, state, (step_keys, v))[1]

    v0 = jnp.zeros((horizon, spec.max_agents, spec.action_dim), jnp.float32)
    w0, jvp = jax.linearize(disturbances, v0)
    vjp = jax.linear_transpose(jvp, v0)

    def power(v, _):
        u = vjp(jvp(v))[0]
        return u / jnp.maximum(jnp.linalg.norm(u), 1e-30), None

    v = jax.random.normal(k_power, v0.shape, v0.dtype)
    v, _ = jax.lax.scan(power, v / jnp.linalg.norm(v), None, length=iters)
    tail = w0[-(horizon // 4) :]
    residual = jnp.sqrt(jnp.mean(jnp.sum(tail**2, axis=(-2, -1))))
    return {"gain": jnp.linalg.norm(jvp(v)), "residual": residual}


def certificate(gamma: float, gain: float, action_dim: int) -> dict:
    """The small-gain condition ``sqrt(m) gamma g < 1`` for a magnitude of l2 gain ``gamma`` and a plant
    loop gain ``g`` (``loop_gain``): ``{"loop", "holds", "largest_gamma"}``, ``largest_gamma = 1 /
    (sqrt(m) g)`` the largest magnitude gain it certifies on this plant (inf for an exact model)."""
    root_m = math.sqrt(action_dim)
    loop = root_m * float(gamma) * float(gain)
    return {
        "loop": loop,
        "holds": bool(loop < 1.0),
        "largest_gamma": math.inf if gain <= 0 else 1.0 / (root_m * float(gain)),
    }


def largest_certified(
    system,
    params_of: Callable[[jax.Array], object],
    errors: Sequence[float],
    gamma: float,
    key: jax.Array,
    num_agents: int,
    **kwargs,
) -> dict:
    """The largest model error of a family that the small-gain condition certifies for a magnitude of
    gain ``gamma``.

    ``params_of(e)``: the plant-and-model parameters at error size ``e`` (traced: all sizes run as one
    vmapped program), ``errors``: increasing sizes from the exact model. Returns ``{"errors",
    "gains", "holds", "largest"}``, ``largest`` the last size before the first one that fails
    (``None`` if the first fails).
    """
    errors = [float(e) for e in errors]
    m = system.spec(params_of(errors[0])).action_dim
    gains = jax.jit(jax.vmap(lambda e: loop_gain(system, params_of(e), key, num_agents, **kwargs)["gain"]))(
        jnp.asarray(errors, jnp.float32)
    )
    gains = np.asarray(gains, np.float64)
    holds = [certificate(gamma, g, m)["holds"] for g in gains]
    largest = None
    for e, ok in zip(errors, holds):
        if not ok:
            break
        largest = e
    return {"errors": errors, "gains": gains.tolist(), "holds": holds, "largest": largest}
