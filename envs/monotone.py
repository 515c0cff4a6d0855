"""The monotone per-agent controller of Cui, Shi, Zhang and Low (2022, "Reinforcement learning for
optimal primary frequency control: a Lyapunov approach"), fitted through a system's dynamics.

``u_i = phi(u_base,i)`` with ``phi`` a stacked-ReLU function, increasing and zero at zero (``phi``),
one ``phi`` shared by every agent (so it transfers to any N). On the power grid, where ``u_base,i =
-k_i omega_i`` (droop), this is ``u_i = -g(omega_i)`` with ``g`` increasing through the origin:
stable by their Lyapunov argument for any parameters. Each agent reads its own base action only,
and since the base controller is zero in padded slots and ``phi(0) = 0``, so is ``u``.

``fit`` trains ``phi`` as they train it, by Adam on the mean team cost of deterministic episodes,
its gradient taken through the dynamics (``NetworkSystem.step`` in a ``lax.scan``). It uses the keys
of ``mad_gnn.rollout.rollout``, so its episodes are that function's for the same key. The power
grid offers it as its reference controller ``monotone`` (``PowerGrid.reference_controllers``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

UNITS = 8  # ReLUs per side
STEPS, BATCH, LR = 200, 32, 0.02  # fit's defaults: Adam steps, episodes per step, learning rate


def _softplus_inv(y):
    return float(np.log(np.expm1(y)))


def init(units: int = UNITS) -> dict:
    """Parameters of ``phi`` that start as droop (``phi(z) = z``): the first slope of each side 1,
    the others 1e-3, thresholds 0.05 apart (``u_base`` is of order 0.1 on the power grids)."""
    slope = jnp.full((2, units), _softplus_inv(1e-3)).at[:, 0].set(_softplus_inv(1.0))
    return {"slope": slope, "gap": jnp.full((2, units - 1), _softplus_inv(0.05))}


def shape(params) -> tuple[jax.Array, jax.Array]:
    """``(slopes (2, K) >= 0, thresholds (2, K) >= 0, the first 0)`` of both sides."""
    slopes = jax.nn.softplus(params["slope"])
    gaps = jnp.cumsum(jax.nn.softplus(params["gap"]), axis=-1)
    return slopes, jnp.concatenate([jnp.zeros_like(gaps[:, :1]), gaps], axis=-1)


def phi(params, z):
    """Cui et al.'s stacked ReLU ``sum_k s+_k relu(z - b+_k) - sum_k s-_k relu(-z - b-_k)``:
    increasing in ``z`` (every slope ``softplus(.) >= 0``), ``phi(0) = 0`` (every threshold >= 0),
    odd-shaped but with its own slopes on each side."""
    s, b = shape(params)
    return (s[0] * jax.nn.relu(z[..., None] - b[0])).sum(-1) - (s[1] * jax.nn.relu(-z[..., None] - b[1])).sum(-1)


def act(system, params, state, env_params) -> jax.Array:
    """``u = phi(u_base)`` ``(max_agents, action_dim)``, zero in padded slots (``u_base`` is there)."""
    return phi(params, system.base_controller(state, env_params))


def episode_cost(system, params, key: jax.Array, env_params, num_agents) -> jax.Array:
    """Minus the team return of one deterministic episode under ``act`` (pure, differentiable in
    ``params``). Keys as ``mad_gnn.rollout.rollout``'s: ``k_reset, k_steps = split(key)``, step t
    steps the system with ``split(split(k_steps, T)[t])[1]``."""
    length = system.spec(env_params).episode_length
    k_reset, k_steps = jax.random.split(key)
    _, state = system.reset(k_reset, env_params, num_agents)

    def body(state, k):
        _, k_env = jax.random.split(k)
        _, state, reward, _, _ = system.step(k_env, state, act(system, params, state, env_params), env_params)
        return state, reward.sum(-1)

    _, team_reward = jax.lax.scan(body, state, jax.random.split(k_steps, length))
    return -team_reward.sum()


def fit(
    system, key: jax.Array, env_params, num_agents, steps: int = STEPS, batch: int = BATCH, lr: float = LR
) -> tuple[dict, list[float]]:
    """``(params, costs)``: ``phi`` fitted by Adam from ``init()`` on the mean ``episode_cost`` of
    ``batch`` episodes per step (step s's episodes from ``split(split(key, steps)[s], batch)``, fresh
    ones every step), and the mean cost of each step's batch. On the host; one jit."""

    def cost(p, keys):
        return jax.vmap(lambda k: episode_cost(system, p, k, env_params, num_agents))(keys).mean()

    opt = optax.adam(lr)

    @jax.jit
    def update(p, state, key):
        c, g = jax.value_and_grad(cost)(p, jax.random.split(key, batch))
        change, state = opt.update(g, state)
        return optax.apply_updates(p, change), state, c

    p = init()
    state, costs = opt.init(p), []
    for k in jax.random.split(key, steps):
        p, state, c = update(p, state, k)
        costs.append(float(c))
    return jax.device_get(p), costs
