"""Theorem 2 measured: how far perturbed closed loops move, for ours (MAD-GNN) and no-stability.

``python -m experiments.robustness [--run RUN_DIR ...] [--ns 5 20] [--episodes 8] [--steps 100]
[--directions deterministic|sampled|adversarial] [--out experiments/results]``

Every perturbed closed loop ``x_hat`` is compared with the nominal one ``x`` of the same episode:
the same start, the same disturbance noise, the same directions, and, for link faults, nested
drops (one uniform draw per link and step, dropped where it is below ``p``, so the links down at
p = 0.1 are also down at 0.3). Directions (``--directions``): ``deterministic`` (default, as in
evaluation: ``D = tanh(mu)``), ``sampled`` (``y ~ N(mu, sigma)`` with the same noise in every loop
of an episode, so D is still a function of the state history), or ``adversarial`` (ours only:
``|D| = 1`` pointing away from the goal, the worst case that Corollary 1 and Theorem 2 allow; an
untrained deterministic direction is ~0.05, which hides the magnitude channel). ``x`` is the stacked error state ``e = [p - g, v]`` of the active agents (``nav.error_state``).
The perturbations (paper, Theorem 2, and issue 11):

* topology: ``comm_radius`` in {0.25, 0.5, 1, 2} (relative to the scenario's radius) and
  ``link_drop_prob`` in {0, 0.1, 0.3, 0.5, 0.9, 1} (symmetric; and 0.5 one-directional);
* weights: the UniMP ``W`` (value) and ``B`` (root) kernels of the magnitude GNN (ours; Theorem
  2's ``Delta W, Delta B``), and of the direction GNN (both), moved by ``eps ||W||_2`` along a fixed
  random direction, ``eps`` in {1e-3, 1e-2, 1e-1, 1};
* the plant: the observer's model (``EnvParams.nominal_*``) off by -90 % ... +200 % in mass,
  damping, sensitivity, and all three together, so ``w_t = x_t - f_nom(x_{t-1}, u_{t-1})`` carries
  model error and is no longer exogenous;
* the disturbance: std x1, x3, x10 of the decaying process, a polynomially decaying l2 sequence
  ``std (1 + t)^-0.6`` and a persistent one (constant std).

Everything a perturbation changes is *data*: one jitted program per policy runs every
perturbation x (team size, episode) pair, vmapped; team sizes share it (the scenario is padded to
``max(ns)`` agents, N is data). Per perturbation it reports ``||x - x_hat||_2`` over the episode,
the final error ``||x_hat_T||``, whether the loop converged (``||x_hat_T|| < 1e-2 ||x_hat_0||``) and
``||x_hat||_2 / ||w||_2``. For the magnitude-weight perturbations it computes Theorem 2's bound
from the parameters (``theorem2_bound``) beside the measured deviation.

Writes ``robustness.json`` (``robustness_trained.json`` with ``--run``), ``robustness.png`` and
``robustness.md`` to ``--out``. Without ``--run`` both policies are untrained (``policy.init``);
with ``--run`` only the given runs' policies are measured (latest checkpoint, ``--run-seed``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time
from typing import Sequence

import mad_gnn  # noqa: F401  (sets the XLA:CPU flag before JAX starts its backend)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from flax import struct  # noqa: E402

from envs import navigation as nav  # noqa: E402
from mad_gnn.gnn import magnitude_gnn_perturbation_terms  # noqa: E402
from mad_gnn.lru import ssm_gain_bound, ssm_lipschitz_bound  # noqa: E402
from mad_gnn.policy import PolicyConfig, make_policy  # noqa: E402

VARIANTS = ("mad_gnn", "no_stability")
LABELS = {"mad_gnn": "ours (MAD-GNN)", "no_stability": "no stability (InforMARL)"}
COLOURS = {"mad_gnn": "tab:blue", "no_stability": "tab:red"}
CONVERGED = 1e-2  # ||x_T|| / ||x_0|| below this: the loop converged
RADII = (0.25, 0.5, 1.0, 2.0)  # x the scenario's comm_radius
DROPS = (0.0, 0.1, 0.3, 0.5, 0.9, 1.0)
EPSILONS = (1e-3, 1e-2, 1e-1, 1.0)
MISMATCH = (-0.9, -0.7, -0.5, -0.3, -0.1, 0.1, 0.3, 0.5, 0.7, 0.9, 1.5, 2.0)  # relative error of the model
ISSUE_MISMATCH = (0.1, 0.3, 0.5)  # the levels issue 11 asks for (both signs)
MODEL_PARAMS = ("mass", "damping", "sensitivity")
W_SCALES = (1.0, 3.0, 10.0)
PROFILES = ("decaying", "l2_polynomial", "persistent")  # w_t profile over time: env's exp(-decay t), (1+t)^-0.6, 1
POLY_POWER = 0.6  # sum_t (1 + t)^-1.2 < inf: l2, and not geometrically decaying
WEIGHT_DIRECTION_SEED = 11  # the fixed random direction of every weight perturbation


# --------------------------------------------------------------------------------------------
# perturbations as data


@struct.dataclass
class Perturbation:
    """One perturbed closed loop; every field is an array, so a batch of them is vmapped."""

    comm_radius: jax.Array  # absolute radius of G_c
    link_drop_prob: jax.Array
    link_drop_symmetric: jax.Array  # bool
    eps_magnitude: jax.Array  # relative size of (dW, dB) in the magnitude GNN
    eps_direction: jax.Array  # relative size of (dW, dB) in the direction GNN
    model: jax.Array  # (3,) factors of the observer's mass, damping, sensitivity (1 = exact model)
    w_scale: jax.Array  # x the scenario's disturbance std
    w_profile: jax.Array  # int32 index into PROFILES


def perturbation_table(env: nav.EnvParams, variant: str, directions: str = "deterministic") -> list[dict]:
    """Every perturbation of the experiment, nominal first: ``[{group, param, size, label, spec}]``.

    ``size`` is what "the perturbation" means in the group: the radius (x the nominal), the drop
    probability, eps, the model's relative error, the disturbance scale. Adversarial directions
    do not read the direction network, so its perturbations are left out there.
    """
    nominal = dict(comm_radius=env.comm_radius, link_drop_prob=0.0, link_drop_symmetric=True, eps_magnitude=0.0,
                   eps_direction=0.0, model=(1.0, 1.0, 1.0), w_scale=1.0, w_profile=0)
    rows = [dict(group="nominal", param="", size=0.0, label="nominal", spec=nominal)]

    def add(group, param, size, label, **change):
        rows.append(dict(group=group, param=param, size=float(size), label=label, spec={**nominal, **change}))

    for r in RADII:
        add("topology", "comm_radius", r, f"radius x{r:g}", comm_radius=r * env.comm_radius)
    for p in DROPS:
        add("topology", "link_drop_prob", p, f"drop {p:g}", link_drop_prob=p)
    add("topology", "link_drop_prob_directed", 0.5, "drop 0.5 (one direction)", link_drop_prob=0.5,
        link_drop_symmetric=False)
    targets = ("magnitude", "direction") if variant == "mad_gnn" else ("direction",)
    for target in targets[:1] if directions == "adversarial" else targets:
        for eps in EPSILONS:
            add("weights", f"{target}_gnn", eps, f"{target} GNN eps {eps:g}", **{f"eps_{target}": eps})
    for i, name in enumerate(MODEL_PARAMS + ("all",)):
        for d in MISMATCH:
            f = [1.0, 1.0, 1.0]
            for j in (range(3) if name == "all" else [i]):
                f[j] = 1.0 + d
            add("plant", name, d, f"nominal {name} {d:+.0%}", model=tuple(f))
    for s in W_SCALES:
        add("disturbance", "scale", s, f"w x{s:g}", w_scale=s)
    add("disturbance", "profile", 1.0, "w l2, (1+t)^-0.6", w_profile=1)
    add("disturbance", "profile", 2.0, "w persistent", w_profile=2)
    return rows


def stack_specs(rows: Sequence[dict]) -> Perturbation:
    col = lambda name, dtype: jnp.asarray([r["spec"][name] for r in rows], dtype)
    return Perturbation(comm_radius=col("comm_radius", jnp.float32), link_drop_prob=col("link_drop_prob", jnp.float32),
                        link_drop_symmetric=col("link_drop_symmetric", bool),
                        eps_magnitude=col("eps_magnitude", jnp.float32), eps_direction=col("eps_direction", jnp.float32),
                        model=col("model", jnp.float32), w_scale=col("w_scale", jnp.float32),
                        w_profile=col("w_profile", jnp.int32))


def _is_unimp_weight(path) -> bool:
    """The ``W`` (value) and ``B`` (root) kernels of a UniMP layer (paper eq. ``gnn_forward``)."""
    names = [getattr(k, "key", None) for k in path]
    return len(names) >= 2 and names[-1] == "kernel" and names[-2] in ("value", "root")


def weight_directions(actor, key) -> dict:
    """A fixed direction of unit spectral norm for every W and B of both GNNs (zeros elsewhere)."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(actor)
    keys = jax.random.split(key, len(leaves))
    out = []
    for k, (path, x) in zip(keys, leaves):
        if _is_unimp_weight(path) and x.ndim == 2:
            g = jax.random.normal(k, x.shape, x.dtype)
            out.append(g / jnp.linalg.norm(g, 2))
        else:
            out.append(jnp.zeros_like(x))
    return jax.tree_util.tree_unflatten(treedef, out)


def perturb_weights(actor, directions, eps_magnitude, eps_direction):
    """``W + eps ||W||_2 G`` for every W, B of the magnitude GNN (``eps_magnitude``) and of the
    direction GNN (``eps_direction``): ``||dW||_2 = eps ||W||_2`` exactly (``directions`` is unit)."""
    def leaf(path, x, g):
        names = [getattr(k, "key", None) for k in path]
        if not _is_unimp_weight(path) or x.ndim != 2:
            return x
        eps = eps_magnitude if names[:2] == ["magnitude", "gnn"] else eps_direction if names[:2] == [
            "direction", "gnn"] else 0.0
        return x + eps * jnp.linalg.norm(x, 2) * g

    return jax.tree_util.tree_map_with_path(leaf, actor, directions)


def disturbance_profile(env: nav.EnvParams, profile, t):
    """``w_t / (std N(0, I))`` at step t = 1, 2, ...: the env's ``exp(-decay t)``, ``(1 + t)^-0.6`` or 1."""
    t = jnp.asarray(t, jnp.float32)
    return jnp.stack([jnp.exp(-env.disturbance_decay * t), (1.0 + t) ** -POLY_POWER, jnp.ones_like(t)])[profile]


# --------------------------------------------------------------------------------------------
# the closed loops (pure)


def perturbed_graph(obs, state: nav.EnvState, env: nav.EnvParams, spec: Perturbation, key):
    """``obs`` with the communication graph of ``spec`` (``key``: the reset/step key), exactly the
    graph ``nav.observe`` builds for ``EnvParams(comm_radius=..., link_drop_prob=...)``."""
    pos, *_ = nav.entity_arrays(state, env)
    adj, dist = nav.communication_graph(pos, obs.node_mask, spec.comm_radius, spec.link_drop_prob,
                                        nav.link_key(key), spec.link_drop_symmetric)
    return obs.replace(adj=adj, edges=dist[..., None])


def observed_disturbance(env: nav.EnvParams, prev: nav.EnvState, action, new: nav.EnvState, injected, model):
    """``w_t = x_t - f_nom(x_{t-1}, u_{t-1})`` with the model's constants ``model * (mass, damping,
    sensitivity)`` as data (``nav.step`` does the same with static ``EnvParams.nominal_*``). The
    exact model returns the injected noise itself, as ``nav.step`` does."""
    action = jnp.where(jnp.isfinite(action).all(axis=-1, keepdims=True), action, 0.0)  # as nav.step
    pos, vel = nav.physics(env, prev, action, mass=env.mass * model[0], damping=env.damping * model[1],
                           sensitivity=env.sensitivity * model[2])
    w = jnp.concatenate([new.agent_pos - pos, new.agent_vel - vel], axis=-1) * prev.agent_mask[:, None]
    return jnp.where(jnp.all(model == 1.0), injected * prev.agent_mask[:, None], w)


DIRECTIONS = ("deterministic", "sampled", "adversarial")


def closed_loop(policy, env: nav.EnvParams, steps: int, directions: str = "deterministic"):
    """``episode(actor, spec, key, n) -> dict`` of one perturbed closed loop (pure, jittable).

    ``key`` fixes the start, the disturbance noise, the action noise and the link draws; the
    perturbation ``spec`` changes nothing else, so two specs with one key are the same episode.
    Returns ``e (T+1, A, 4)``, the MAD correction ``v = u - u_base (T, A, 2)`` (the action itself
    for no-stability), the disturbance the policy saw ``w_seen (T, A, 4)`` (``w_0 = e_0`` first),
    the injected ``w (T, A, 4)``, the largest in- or out-degree of ``G_c`` at every step ``(T,)``, and
    ``nonlinear (T,)``: some agent touched another or an obstacle, or had its speed clipped (where
    the plant leaves the linear regime that ``plant_gain`` describes).
    """
    if directions not in DIRECTIONS:
        raise ValueError(f"directions must be one of {DIRECTIONS}, got {directions!r}")
    if directions == "adversarial" and not policy.config.is_mad:
        raise ValueError("adversarial directions replace D in u = u_base + M D: they need a MAD policy")
    A = env.max_agents

    def degree(adj):
        return jnp.maximum(adj.sum(0).max(), adj.sum(1).max())

    def episode(actor, spec: Perturbation, key, n):
        k_reset, k_dist, k_act, k_links = jax.random.split(key, 4)
        obs, state = nav.reset(k_reset, env, n)
        obs = perturbed_graph(obs, state, env, spec, k_reset)
        noise = jax.random.normal(k_dist, (steps, A, nav.DIST_DIM))
        t = jnp.arange(1, steps + 1)
        scale = spec.w_scale * env.disturbance_std * disturbance_profile(env, spec.w_profile, t)
        w = scale[:, None, None] * noise * state.agent_mask[None, :, None]
        step_keys = jax.random.split(k_links, steps)  # the step keys: only the link draws use them

        def body(c, xs):
            state, obs, carry = c
            w_t, k_a, k_s = xs
            carry, rec = policy.act(actor, carry, obs, k_a, deterministic=directions == "deterministic")
            u = rec.action
            if directions == "adversarial":
                gp = obs.agent_obs[:, 4:6]
                away = -gp / jnp.maximum(jnp.linalg.norm(gp, axis=-1, keepdims=True), 1e-12)
                u = (rec.u_base + rec.magnitude[:, None] * away) * obs.agent_mask[:, None]
            obs_new, new, _, _, info = nav.step(k_s, state, u, env, disturbance=w_t)
            speed = jnp.linalg.norm(new.agent_vel - w_t[:, 2:], axis=-1)  # after the clip, before w
            clipped = (speed >= env.max_speed * (1 - 1e-5)) & state.agent_mask
            nonlinear = jnp.any(clipped | (info.agent_collisions > 0) | info.obstacle_collisions)
            new = new.replace(disturbance=observed_disturbance(env, state, u, new, w_t, spec.model))
            obs_new = perturbed_graph(obs_new.replace(disturbance=new.disturbance), new, env, spec, k_s)
            v = u - rec.u_base
            out = dict(e=nav.error_state(new), v=v, w_seen=obs.disturbance, degree=degree(obs.adj), nonlinear=nonlinear)
            return (new, obs_new, carry), out

        xs = (w, jax.random.split(k_act, steps), step_keys)
        _, traj = jax.lax.scan(body, (state, obs, policy.initial_carry()), xs)
        traj["e"] = jnp.concatenate([nav.error_state(state)[None], traj["e"]])
        traj["w"] = w
        return traj

    return episode


def run_program(policy, env: nav.EnvParams, steps: int, directions: str = "deterministic", jit=jax.jit):
    """``run(actor, specs (C,), keys (B,), ns (B,)) -> dict of (C, B, ...)``: every perturbation of
    every episode in one jitted, doubly vmapped program. The perturbed actor is built inside, so
    the weight perturbation is data too."""
    episode = closed_loop(policy, env, steps, directions)
    directions_key = jax.random.PRNGKey(WEIGHT_DIRECTION_SEED)

    def one_spec(actor, spec, keys, ns):
        actor_hat = {"actor": perturb_weights(actor["actor"], weight_directions(actor["actor"], directions_key),
                                              spec.eps_magnitude, spec.eps_direction)}
        return jax.vmap(episode, (None, None, 0, 0))(actor_hat, spec, keys, ns)

    return jit(jax.vmap(one_spec, (None, 0, None, None)))


# --------------------------------------------------------------------------------------------
# Theorem 2's bound


def plant_gain(env: nav.EnvParams, kp: float, grid: int = 200_001) -> float:
    """``gamma(F)``: the l2 gain from the MAD correction ``v = u - u_base`` to ``e = [p - g, v]`` of
    the plant pre-stabilised by ``u_base = K_p (g - p)`` (Assumption 1), without contacts and speed
    clipping, where it is linear (per agent and axis, ``e_t = A e_{t-1} + b v_{t-1}``):

        v' = (1 - d) v + (s dt / m)(-K_p p~ + c),   p~' = p~ + dt v'.

    Its H-infinity norm ``sup_w sigma_max((e^{iw} I - A)^{-1} b)``, on a frequency grid (the peak is
    smooth; the grid's error is far below the digits reported). Finite-horizon gains are below it.
    """
    k = env.sensitivity * env.dt / env.mass
    a = np.array([[1.0 - k * kp * env.dt, (1.0 - env.damping) * env.dt], [-k * kp, 1.0 - env.damping]])
    b = np.array([k * env.dt, k])
    if np.max(np.abs(np.linalg.eigvals(a))) >= 1:
        return math.inf  # the base controller does not stabilise this plant
    z = np.exp(1j * np.linspace(0.0, np.pi, grid))
    det = (z - a[0, 0]) * (z - a[1, 1]) - a[0, 1] * a[1, 0]
    # (zI - A)^{-1} b by the adjugate: one column, so sigma_max is its Euclidean norm
    h0 = ((z - a[1, 1]) * b[0] + a[0, 1] * b[1]) / det
    h1 = (a[1, 0] * b[0] + (z - a[0, 0]) * b[1]) / det
    return float(np.max(np.sqrt(np.abs(h0) ** 2 + np.abs(h1) ** 2)))


def base_gain(actor, config: PolicyConfig) -> float:
    """``K_p`` of the base controller (learned as ``exp(log_kp)`` with ``learn_kp``)."""
    return float(np.exp(actor["log_kp"])) if "log_kp" in actor else float(config.kp)


def theorem2_bound(actor, actor_hat, max_degree, max_degree_hat, w_norm, gamma_f, config: PolicyConfig) -> dict:
    """Theorem 2 for this policy, from the parameters: bounds on ``||v - v_hat||_2`` and ``||x - x_hat||_2``.

    The paper's proof, with the constants of this implementation:

        ||M - M_hat|| <= ||SSM(z) - SSM(z_hat)|| <= L_SSM ||z - z_hat|| <= L_SSM lemma ||w||   (Lemma 1)
        ||M_hat||     <= gamma(SSM) ||z_hat||    <= gamma(SSM) prod_k zeta_k ||w||          (Corollary 1)
        ||v - v_hat|| <= sqrt(2) (||M - M_hat|| + 2 ||M_hat||)       (|D_k| <= 1 per component: ||D||_2 <= sqrt 2)
        ||x - x_hat|| <= gamma(F) ||v - v_hat||

    ``lemma``, ``zeta`` from ``magnitude_gnn_perturbation_terms`` (any graphs of maximum degree
    ``max_degree`` / ``max_degree_hat``: the two loops' graphs differ because their states do);
    ``L_SSM`` is the SSM's incremental gain (``ssm_lipschitz_bound``), the ``gamma(LRU)`` of the
    first term; ``|min(||s||, m_max) - min(||s_hat||, m_max)| <= ||s - s_hat||``. The SSM is not
    perturbed. ``w_norm`` is ``||w||_2`` of the disturbance the policies saw (the same sequence in both
    loops: no model mismatch). ``gamma_f`` is ``plant_gain``: the last line holds while the plant
    is in its linear regime (no contact, no speed clipping); the first three hold always.
    """
    mag, mag_hat = actor["magnitude"], actor_hat["magnitude"]
    terms = magnitude_gnn_perturbation_terms(mag["gnn"], mag_hat["gnn"], max_degree, max_degree_hat,
                                             config.mag_self_loops, config.mag_gnn_heads)
    l_ssm, g_ssm = ssm_lipschitz_bound(mag["ssm"]), ssm_gain_bound(mag["ssm"])
    v_bound = math.sqrt(2.0) * w_norm * (l_ssm * terms["lemma"] + 2.0 * g_ssm * terms["gain_hat"])
    return {"v": v_bound, "x": gamma_f * v_bound, "lemma": terms["lemma"], "gain_hat": terms["gain_hat"],
            "rho": terms["rho"], "zeta": terms["zeta"], "delta": terms["delta"], "ssm_lipschitz": l_ssm,
            "ssm_gain": g_ssm}


# --------------------------------------------------------------------------------------------
# one policy: run and summarise


def l2(x, axes):
    return np.sqrt(np.sum(np.asarray(x, np.float64) ** 2, axis=axes))


def measure(policy, actor, env: nav.EnvParams, ns: Sequence[int], steps: int, episodes: int, key,
            directions: str = "deterministic", rows: Sequence[dict] | None = None, jit=jax.jit) -> dict:
    """Run every perturbation of ``perturbation_table`` (or ``rows``) and summarise per (row, N).

    Returns ``{"rows": [...], "wall_s", "raw": {...}}``; ``raw`` holds per-episode arrays ``(C, B)``
    (rows x episodes, the N-major order of ``ns``) for the tests.
    """
    variant = policy.config.variant
    ns = [int(n) for n in ns]
    if not ns or min(ns) < 1 or max(ns) > env.max_agents:
        raise ValueError(f"team sizes must be in [1, max_agents={env.max_agents}], got {ns}")
    env = dataclasses.replace(env, episode_length=int(steps))
    rows = perturbation_table(env, variant, directions) if rows is None else list(rows)
    if rows[0]["group"] != "nominal":
        raise ValueError("the first perturbation must be the nominal loop")
    specs = stack_specs(rows)
    keys = jax.random.split(key, len(ns) * episodes)
    n_arr = jnp.repeat(jnp.asarray(ns, jnp.int32), episodes)
    t0 = time.perf_counter()
    out = jax.device_get(run_program(policy, env, steps, directions, jit)({"actor": actor}, specs, keys, n_arr))
    wall = time.perf_counter() - t0

    e, v, w, w_seen = out["e"], out["v"], out["w"], out["w_seen"]  # (C, B, T(+1), A, k)
    dev = l2(e - e[:1], (2, 3, 4))  # (C, B)  ||x - x_hat||_2 over the episode
    dev_v = l2(v - v[:1], (2, 3, 4))
    x_norm = l2(e, (2, 3, 4))
    e_t = l2(e, (3, 4))  # (C, B, T+1)
    w_all = np.concatenate([e[:, :, :1], w], axis=2)  # the exogenous w, with w_0 = x_0 (paper)
    gain = x_norm / l2(w_all, (2, 3, 4))
    model_error = l2(w_seen - np.concatenate([e[:, :, :1], w[:, :, :-1]], axis=2), (2, 3, 4))
    nonlinear = np.asarray(out["nonlinear"]).any(axis=2)  # (C, B)
    linear = ~nonlinear & ~nonlinear[:1]  # both loops stayed contact-free and unclipped

    bound = None
    if variant != "no_stability":
        kp = base_gain(actor, policy.config)
        gamma_f = plant_gain(env, kp)
        weights = [i for i, r in enumerate(rows) if r["group"] == "weights" and r["param"] == "magnitude_gnn"]
        deg = np.asarray(out["degree"]).max(axis=2)  # (C, B) the largest degree over the episode
        w_norm = l2(w_seen, (2, 3, 4))

        @jit
        def bounds_of(actor, eps, d0, d1, wn):  # per episode; with eps and with 0: the bound and its floor
            unit = weight_directions(actor, jax.random.PRNGKey(WEIGHT_DIRECTION_SEED))
            hat = perturb_weights(actor, unit, eps, 0.0)
            one = lambda h: jax.vmap(lambda a, b, c: theorem2_bound(actor, h, a, b, c, gamma_f, policy.config))(d0, d1, wn)
            return one(hat), one(actor)["x"]

        bound = {"gamma_f": gamma_f, "kp": kp, "rows": {}}
        for i in weights:
            b, floor = jax.device_get(bounds_of(actor, jnp.float32(rows[i]["spec"]["eps_magnitude"]),
                                                jnp.asarray(deg[0]), jnp.asarray(deg[i]),
                                                jnp.asarray(w_norm[i], jnp.float32)))
            bound["rows"][i] = {**b, "x_eps0": floor}  # the floor the bound keeps at eps = 0

    summary = []
    for i, r in enumerate(rows):
        for j, n in enumerate(ns):
            sl = slice(j * episodes, (j + 1) * episodes)
            ratio = e_t[i, sl, -1] / e_t[i, sl, 0]
            row = {"variant": variant, "N": n, "episodes": episodes, "group": r["group"], "param": r["param"], "size": r["size"],
                   "label": r["label"],
                   "dev_mean": float(dev[i, sl].mean()), "dev_median": float(np.median(dev[i, sl])),
                   "dev_max": float(dev[i, sl].max()),
                   "rel_dev_mean": float((dev[i, sl] / x_norm[0, sl]).mean()),
                   "dev_v_mean": float(dev_v[i, sl].mean()),
                   "linear_episodes": int(linear[i, sl].sum()),
                   "dev_mean_linear": float(dev[i, sl][linear[i, sl]].mean()) if linear[i, sl].any() else None,
                   "initial_mean": float(e_t[i, sl, 0].mean()),
                   "final_mean": float(e_t[i, sl, -1].mean()), "final_max": float(e_t[i, sl, -1].max()),
                   "final_ratio_max": float(ratio.max()),
                   "converged_frac": float(np.mean(ratio < CONVERGED)),
                   "finite": bool(np.isfinite(e_t[i, sl]).all()),
                   "l2_gain_max": float(gain[i, sl].max()),
                   "model_error_mean": float(model_error[i, sl].mean())}
            if bound is not None and i in bound["rows"]:
                b = bound["rows"][i]
                row.update({"bound_v_mean": float(np.mean(b["v"][sl])), "bound_x_mean": float(np.mean(b["x"][sl])),
                            "bound_x_eps0_mean": float(np.mean(b["x_eps0"][sl])),
                            "bound_v_holds": bool(np.all(dev_v[i, sl] <= b["v"][sl])),
                            "bound_x_holds": bool(np.all(dev[i, sl] <= b["x"][sl])),
                            "bound_x_holds_linear": bool(np.all((dev[i, sl] <= b["x"][sl])[linear[i, sl]])),
                            "lemma_mean": float(np.mean(b["lemma"][sl])),
                            "gain_hat_mean": float(np.mean(b["gain_hat"][sl])),
                            "ssm_lipschitz": float(np.mean(b["ssm_lipschitz"])), "ssm_gain": float(np.mean(b["ssm_gain"])),
                            "rho": np.mean(b["rho"][sl], axis=0).tolist(), "zeta": np.mean(b["zeta"][sl], axis=0).tolist(),
                            "delta": np.mean(b["delta"][sl], axis=0).tolist(), "gamma_f": bound["gamma_f"]})
            summary.append(row)
    raw = {"linear": linear, "dev": dev, "dev_v": dev_v, "e_t": e_t, "gain": gain, "bound": bound, "v_norm": l2(v, (2, 3, 4)),
           "w_seen_norm": l2(w_seen, (2, 3, 4)), "model_error": model_error, "degree": np.asarray(out["degree"])}
    return {"rows": summary, "wall_s": wall, "raw": raw}


# --------------------------------------------------------------------------------------------
# the statements of issue 11


def _increasing(values) -> bool:
    return all(b > a for a, b in zip(values, values[1:]))


def sweeps(rows: list[dict], variant: str, n: int, stat: str = "dev_mean") -> dict:
    """Ordered ``[(size, deviation)]`` per sweep, starting from the nominal loop (size 0, or 1 for
    the radius and the disturbance scale), for the "deviation grows" statement. ``stat``: the
    deviation's mean over episodes, or ``"dev_median"``."""
    mine = [r for r in rows if r["variant"] == variant and r["N"] == n]
    nominal = [r[stat] for r in mine if r["group"] == "nominal"][0]

    def get(group, param, at):  # the sweep's points, with the nominal loop at size ``at``
        pts = {r["size"]: r[stat] for r in mine if r["group"] == group and r["param"] == param}
        return sorted({at: nominal, **pts}.items())

    radius = get("topology", "comm_radius", 1.0)
    out = {"radius shrinks": [(s, d) for s, d in radius if s <= 1][::-1],
           "radius grows": [(s, d) for s, d in radius if s >= 1],
           "link drops": get("topology", "link_drop_prob", 0.0),
           "disturbance scale": get("disturbance", "scale", 1.0)}
    for target in ("magnitude_gnn", "direction_gnn"):
        if any(r["param"] == target for r in mine):
            out[f"{target} weights"] = get("weights", target, 0.0)
    for p in MODEL_PARAMS + ("all",):
        pts = get("plant", p, 0.0)
        out[f"model {p} under"] = [(-s, d) for s, d in pts if s <= 0][::-1]
        out[f"model {p} over"] = [(s, d) for s, d in pts if s >= 0]
    return out


def statements(rows: list[dict], ns: Sequence[int], variants: Sequence[str]) -> dict:
    """Check the statements of issue 11 on the measured rows; every entry says whether it holds."""
    out = {}
    for stat, what in (("dev_mean", ""), ("dev_median", " (median over episodes)")):
        grows = {}
        for variant in variants:
            for n in ns:
                for name, pts in sweeps(rows, variant, n, stat).items():
                    if name.startswith("model") and variant == "no_stability":
                        continue  # no-stability never reads w: its loop cannot see the model
                    if name.startswith("model"):
                        pts = [p for p in pts if abs(p[0]) <= max(ISSUE_MISMATCH) + 1e-9]
                    grows[f"{variant} N={n} {name}"] = {"points": pts, "holds": _increasing([d for _, d in pts])}
        out["deviation grows with the perturbation" + what] = {
            "holds": all(g["holds"] for g in grows.values()),
            "failing": [k for k, g in grows.items() if not g["holds"]], "sweeps": grows}

    def stable(variant, group):
        sel = [r for r in rows if r["variant"] == variant and r["group"] in group]
        return sel, all(r["converged_frac"] == 1.0 and r["finite"] for r in sel)

    if "mad_gnn" in variants:
        sel, ok = stable("mad_gnn", ("nominal", "topology"))
        out["ours stays stable under every topology fault"] = {
            "holds": ok, "worst_final_ratio": max(r["final_ratio_max"] for r in sel),
            "not_converged": [f"N={r['N']} {r['label']}" for r in sel if r["converged_frac"] < 1.0]}
        bound_rows = [r for r in rows if "bound_x_holds" in r]
        out["measured deviation <= Theorem 2 bound (weights)"] = {
            "holds": all(r["bound_v_holds"] and r["bound_x_holds_linear"] for r in bound_rows),
            "holds_v": all(r["bound_v_holds"] for r in bound_rows),
            "holds_x_linear_episodes": all(r["bound_x_holds_linear"] for r in bound_rows),
            "holds_x_all_episodes": all(r["bound_x_holds"] for r in bound_rows),
            "linear_episodes": sum(r["linear_episodes"] for r in bound_rows),
            "episodes": len(bound_rows) * episodes_of(rows),
            "bound_over_measured_min": min(r["bound_x_mean"] / max(r["dev_mean"], 1e-30) for r in bound_rows),
            "note": "v = u - u_base: rigorous for any plant; x: rigorous on episodes where both loops stay "
                    "contact-free and unclipped (gamma(F) is the linear plant's)"}
        plant = [r for r in rows if r["variant"] == "mad_gnn" and r["group"] == "plant"]
        out["ours under model mismatch"] = mismatch_verdict(plant)
    if "no_stability" in variants:
        sel, ok = stable("no_stability", ("nominal", "topology"))
        out["no-stability does not stay stable"] = {
            "holds": not ok, "converged_frac_max": max(r["converged_frac"] for r in sel),
            "final_ratio_min": min(r["final_ratio_max"] for r in sel)}
    return out


def episodes_of(rows: list[dict]) -> int:
    return rows[0]["episodes"] if rows else 0


def mismatch_verdict(plant_rows: list[dict]) -> dict:
    """Per model constant: the mismatches at which every episode converged, and the largest |d|
    up to which all of them did (on both sides)."""
    out = {}
    for p in MODEL_PARAMS + ("all",):
        sel = sorted((r for r in plant_rows if r["param"] == p), key=lambda r: r["size"])
        ok = {}
        for r in sel:
            ok.setdefault(r["size"], True)
            ok[r["size"]] &= r["converged_frac"] == 1.0 and r["finite"]
        failing = sorted(s for s, good in ok.items() if not good)

        def stable_up_to(levels):  # the largest |d| with every smaller level converged too
            best = 0.0
            for d in sorted(levels, key=abs):
                if not ok[d]:
                    break
                best = abs(d)
            return best

        out[p] = {"stable_up_to_under": stable_up_to([s for s in ok if s < 0]),
                  "stable_up_to_over": stable_up_to([s for s in ok if s > 0]), "failing": failing,
                  "issue_levels_hold": all(ok.get(sg * d, True) for d in ISSUE_MISMATCH for sg in (-1, 1))}
    out["holds_at_issue_levels"] = all(v["issue_levels_hold"] for v in out.values() if isinstance(v, dict))
    return out


# --------------------------------------------------------------------------------------------
# output


def plot(rows: list[dict], ns: Sequence[int], variants: Sequence[str], path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    styles = {n: ls for n, ls in zip(ns, ("-", "--", ":", "-."))}

    def line(ax, variant, n, pts, label=None, **kw):
        pts = [(x, y) for x, y in pts if y > 0]  # the nominal loop's 0 has no place on a log axis
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, styles[n], color=kw.pop("color", COLOURS[variant]), marker="o", ms=3, label=label, **kw)

    for variant in variants:
        for n in ns:
            sw = sweeps(rows, variant, n)
            lab = f"{LABELS[variant]}, N={n}"
            line(axes[0, 0], variant, n, sorted(sw["radius shrinks"] + sw["radius grows"][1:]), lab)
            line(axes[0, 1], variant, n, sw["link drops"], lab)
            for target, marker in (("magnitude_gnn", "o"), ("direction_gnn", "s")):
                if f"{target} weights" in sw:
                    line(axes[0, 2], variant, n, sw[f"{target} weights"][1:], f"{lab}, {target.split('_')[0]}",
                         alpha=1.0 if target == "magnitude_gnn" else 0.5)
            line(axes[1, 1], variant, n, sw["disturbance scale"], lab)
            if variant == "mad_gnn":
                b = sorted((r["size"], r["bound_x_mean"]) for r in rows
                           if r["variant"] == variant and r["N"] == n and "bound_x_mean" in r)
                line(axes[0, 2], variant, n, b, f"Theorem 2 bound, N={n}", color="k")
                plant = sorted((r["size"], r["final_max"]) for r in rows if r["variant"] == variant and r["N"] == n
                               and r["group"] == "plant" and r["param"] == "all")
                line(axes[1, 0], variant, n, plant, f"{lab}: all three constants")
                for p, c in zip(MODEL_PARAMS, ("tab:green", "tab:purple", "tab:orange")):
                    pts = sorted((r["size"], r["final_max"]) for r in rows if r["variant"] == variant and r["N"] == n
                                 and r["group"] == "plant" and r["param"] == p)
                    line(axes[1, 0], variant, n, pts, f"N={n}: {p}" if n == ns[0] else None, color=c, alpha=0.7)
            conv = sorted((r["size"], r["final_max"]) for r in rows if r["variant"] == variant and r["N"] == n
                          and r["group"] == "topology" and r["param"] == "link_drop_prob")
            line(axes[1, 2], variant, n, conv, lab)
    for ax, (t, xl) in zip(axes.flat, [("topology: communication radius", "radius (x nominal)"),
                                       ("topology: link drops", "link_drop_prob"),
                                       ("weights: (dW, dB) = eps (||W||, ||B||)", "eps"),
                                       ("plant: model error in the observer", "relative error of the model"),
                                       ("disturbance: std scale", "scale"),
                                       ("final error under link drops", "link_drop_prob")]):
        ax.set_title(t, fontsize=10)
        ax.set_xlabel(xl)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.25)
    for ax in (axes[0, 0], axes[0, 1], axes[0, 2], axes[1, 1]):
        ax.set_ylabel(r"$\|x - \hat x\|_2$ (mean over episodes)")
    axes[1, 0].set_ylabel(r"$\max \|\hat x_T\|$ over episodes")
    axes[1, 2].set_ylabel(r"$\max \|\hat x_T\|$ over episodes")
    axes[0, 0].set_xscale("log", base=2)
    axes[0, 2].set_xscale("log")
    axes[1, 1].set_xscale("log")
    for ax in axes.flat:
        ax.legend(fontsize=6)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(rows: list[dict], verdicts: dict, header: str) -> str:
    lines = [header, "", "| variant | N | perturbation | ||x - x̂||₂ mean | rel. | final ||x̂_T|| mean / max | converged | "
             "||x̂||₂/||w||₂ max | bound ||x - x̂|| (Thm 2) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        bound = (f"{r['bound_x_mean']:.3g} (at eps=0: {r['bound_x_eps0_mean']:.3g}; "
                 f"{'holds' if r['bound_x_holds'] else 'VIOLATED'})" if "bound_x_mean" in r else "")
        lines.append(f"| {r['variant']} | {r['N']} | {r['label']} | {r['dev_mean']:.3g} | {r['rel_dev_mean']:.2g} | "
                     f"{r['final_mean']:.2g} / {r['final_max']:.2g} | {r['converged_frac']:.0%} | {r['l2_gain_max']:.3g} | "
                     f"{bound} |")
    lines += ["", "## Statements", ""]
    for name, v in verdicts.items():
        if "holds" in v:
            extra = {k: val for k, val in v.items() if k not in ("holds", "sweeps")}
            lines.append(f"- **{name}**: {'holds' if v['holds'] else 'does not hold'} {json.dumps(extra)}")
        else:
            lines.append(f"- **{name}**: {json.dumps(v)}")
    return "\n".join(lines) + "\n"


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", nargs="+", default=[], help="run directories (mad_gnn and/or no_stability); "
                    "default: both policies untrained")
    ap.add_argument("--run-seed", type=int, default=0, help="which seed of a multi-seed run")
    ap.add_argument("--ns", type=int, nargs="+", default=[5, 20])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--directions", choices=DIRECTIONS, default="deterministic",
                    help="D = tanh(mu); sampled with the same noise in every loop of an episode; or (ours only) "
                         "|D| = 1 away from the goal")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="experiments/results")
    ap.add_argument("--tag", default="", help="suffix of the output files")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    k_init, k_episodes = jax.random.split(jax.random.PRNGKey(args.seed))
    A = max(args.ns)
    policies = {}
    try:
        if args.run:
            from experiments.fig_stability import trained

            for run_dir in args.run:
                variant, policy, params, env, info = trained(run_dir, A, args.run_seed)
                if variant not in VARIANTS:
                    raise ValueError(f"{run_dir} is a {variant!r} run; this experiment compares {VARIANTS}")
                # the nominal loop has no link drops and the exact model: a run trained otherwise
                # would be measured against a baseline other than its own scenario
                odd = {k: getattr(env, k) for k in ("link_drop_prob", "nominal_mass", "nominal_damping",
                                                     "nominal_sensitivity") if getattr(env, k) not in (0.0, None)}
                if odd:
                    raise ValueError(f"{run_dir} was trained with {odd}; this experiment's nominal loop has no "
                                     "link drops and the exact model, so it would not be that run's scenario")
                policies[variant] = (policy, params["actor"], env, info)
        else:
            env = nav.EnvParams(max_agents=A)
            for variant in VARIANTS if args.directions != "adversarial" else ("mad_gnn",):
                policy = make_policy(PolicyConfig(variant=variant), nav.spec(env))
                info = {"policy": "untrained", "init_key": f"split(PRNGKey({args.seed}))[0]"}
                policies[variant] = (policy, policy.init(k_init)["actor"], env, info)
    except ValueError as e:  # CheckpointError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    rows, meta = [], {}
    for variant, (policy, actor, env, info) in policies.items():
        if args.directions == "adversarial" and not policy.config.is_mad:
            print(f"{variant}: skipped (adversarial directions need a magnitude)")
            continue
        res = measure(policy, actor, env, args.ns, args.steps, args.episodes, k_episodes, args.directions)
        rows += res["rows"]
        meta[variant] = {**info, "wall_s": res["wall_s"], "scenario": dataclasses.asdict(env)}
        print(f"{variant}: {len(res['rows'])} rows in {res['wall_s']:.1f} s", flush=True)
    if not rows:
        print("error: nothing to measure (adversarial directions need a mad_gnn policy)", file=sys.stderr)
        return 2
    measured = sorted({r["variant"] for r in rows}, key=VARIANTS.index)
    verdicts = statements(rows, args.ns, measured)
    wall = time.perf_counter() - t0

    trained_runs = bool(args.run)
    stem = ("robustness" + ("_trained" if trained_runs else "")
            + ("" if args.directions == "deterministic" else f"_{args.directions}") + args.tag)
    what = "trained checkpoints" if trained_runs else "untrained policies (fresh policy.init)"
    header = (f"# Robustness (Theorem 2): {what}\n\n{args.episodes} episodes per N = {args.ns}, {args.steps} steps, "
              f"{args.directions} directions, seed {args.seed}. Deviation = ||x - x̂||₂ over the episode against the "
              f"nominal loop of the same episode; converged: ||x̂_T|| < {CONVERGED:g} ||x̂_0||.")
    from experiments.bench_common import machine

    payload = {"what": what, "command": "python -m experiments.robustness " + " ".join(argv or sys.argv[1:]),
               "ns": args.ns, "episodes": args.episodes, "steps": args.steps, "directions": args.directions,
               "seed": args.seed, "converged_if_final_over_initial_below": CONVERGED, "policies": meta,
               "statements": verdicts, "rows": rows, "wall_s": wall, "machine": machine()}
    (out / f"{stem}.json").write_text(json.dumps(_jsonable(payload), indent=1))
    (out / f"{stem}.md").write_text(markdown(rows, _jsonable(verdicts), header))
    plot(rows, args.ns, measured, out / f"{stem}.png", f"Robustness (Theorem 2), {what}, {args.directions} directions")
    for name, v in verdicts.items():
        print(f"{name}: " + (("holds" if v["holds"] else "does NOT hold") if "holds" in v else json.dumps(_jsonable(v))))
    print(f"wrote {out / stem}.json/.md/.png ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
