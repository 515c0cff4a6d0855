"""Theorem 2 measured: how far perturbed closed loops move, for ours (MAD-GNN) and no-stability.

``python -m experiments.paper.robustness [--system navigation|power_grid] [--run RUN_DIR ...] [--ns ...]
[--episodes 8] [--steps S] [--directions deterministic|sampled|adversarial] [--out experiments/results]``

Every closed loop is ``mad_gnn.rollout.rollout`` on a network system, and every perturbation is a
value of the system's parameters: a perturbation spec maps to ``env_params.replace(...)`` of
pytree leaves (``spec_params``), and the specs that share their static fields are one program, a
``vmap`` over the stacked leaves (``sweep_program``); static fields (navigation's
``link_drop_symmetric``, the power grid's ``comm_graph`` and ``num_line_trips``) give one program
each. Weight perturbations are data too: the perturbed actor is built inside the program.

Each perturbed loop ``x_hat`` is compared with the nominal loop ``x`` of the same episode (the
same key): the same start, disturbance noise and action noise, and, for link faults, nested drops
(the system draws one uniform number per link and step from the step key and drops the link where
it is below ``p``, so the links down at p = 0.1 are also down at 0.3). Directions
(``--directions``): ``deterministic`` (default, as in evaluation: ``D = tanh(mu)``), ``sampled``
(``y ~ N(mu, sigma)`` with the same noise in every loop of an episode, so D is still a function of
the state history), or ``adversarial`` (ours only: ``D = -u_base / |u_base|``, ``|D| = 1``
opposite the base controller, the worst case that Corollary 1 and Theorem 2 allow; for navigation
that is away from the goal; an untrained deterministic direction is ~0.05, which hides the
magnitude channel). ``x`` is the stacked error state of the active agents
(``system.error_state``).

Each system declares its perturbations (``SETUPS``):

* navigation (``EnvParams``): topology, ``comm_radius`` in {0.25, 0.5, 1, 2} x the scenario's,
  ``link_drop_prob`` in {0, 0.1, 0.3, 0.5, 0.9, 1} (symmetric; and 0.5 one-directional); weights,
  the UniMP ``W`` (value) and ``B`` (root) kernels of the magnitude GNN (ours; Theorem 2's
  ``Delta W, Delta B``) and of the direction GNN (both), moved by ``eps ||W||_2`` along a fixed
  random direction, ``eps`` in {1e-3, 1e-2, 1e-1, 1}; the plant, the observer's model
  (``nominal_mass``, ``nominal_damping``, ``nominal_sensitivity``) off by -90 % ... +200 % alone and
  all three together, so ``w_t = x_t - f_nom(x_{t-1}, u_{t-1})`` carries model error and is no
  longer exogenous; the disturbance, ``disturbance_std`` x1, x3, x10, a persistent sequence
  (``disturbance_decay = 0``) and a polynomially decaying l2 one, ``std (1 + t)^-0.6``
  (``PolynomialDisturbance``: the one row the parameters cannot express).
* power grid (``PowerGridParams``): topology, ``link_drop_prob`` as navigation's, and
  ``comm_radius`` in {0.5, 1, 1.5, 2, 3} with ``comm_graph = "radius"`` against the nominal
  lines graph; weights as navigation's; the plant, ``num_line_trips`` 1 and 2 (lost in the plant,
  not in the model: the residual stays nonzero, w is not in l_p), a ``power_step`` of 0.1 and
  0.3 pu and a ``generator_trip`` (sustained, unknown to the model: w is not in l_p either), the model's
  ``nominal_inertia_scale``, ``nominal_damping_scale`` (alone and both) off by -90 % ... +200 %;
  the disturbance, ``disturbance_std`` x3, x10 and a persistent sequence.

Per perturbation it reports ``||x - x_hat||_2`` over the episode, the final error ``||x_hat_T||``,
whether the loop converged (``||x_hat_T|| < 1e-2 ||x_hat_0||``) and ``||x_hat||_2 / ||w||_2`` (w the
injected disturbance, ``w_0 = x_0``). For the magnitude-weight perturbations it computes Theorem 2's
bound from the parameters (``theorem2_bound``): on ``||v - v_hat||`` (v = u - u_base, for any
plant) for both systems, and on ``||x - x_hat||`` for navigation, whose pre-stabilised plant has
the gain ``plant_gain``; the power grid's ``gamma(F)`` (the swing equations under droop, a
nonlinear plant on a random grid) is not available, so there only the v-bound is reported.

Writes ``robustness.json`` (``robustness_trained.json`` with ``--run``; ``_<directions>`` unless
deterministic), ``.png`` and ``.md`` to ``--out``; the power grid's files are
``robustness_power_grid*``. Without ``--run`` both policies are untrained (``policy.init``); with
``--run`` only the given runs' policies are measured (latest checkpoint, ``--run-seed``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import navigation as nav
from envs import power_grid as pg
from envs.system import NetworkSystem
from mad_gnn.cli import prepare
from mad_gnn.gnn import magnitude_gnn_perturbation_terms
from mad_gnn.lru import ssm_gain_bound, ssm_lipschitz_bound
from mad_gnn.policy import PolicyConfig, make_policy
from mad_gnn.rollout import rollout

VARIANTS = ("mad_gnn", "no_stability")
LABELS = {"mad_gnn": "ours (MAD-GNN)", "no_stability": "no stability (InforMARL)"}
COLOURS = {"mad_gnn": "tab:blue", "no_stability": "tab:red"}
CONVERGED = 1e-2  # ||x_T|| / ||x_0|| below this: the loop converged
RADII = (0.25, 0.5, 1.0, 2.0)  # navigation: x the scenario's comm_radius
GRID_RADII = (0.5, 1.0, 1.5, 2.0, 3.0)  # power grid: comm_radius of comm_graph="radius" (unit bus density)
DROPS = (0.0, 0.1, 0.3, 0.5, 0.9, 1.0)
EPSILONS = (1e-3, 1e-2, 1e-1, 1.0)
MISMATCH = (-0.9, -0.7, -0.5, -0.3, -0.1, 0.1, 0.3, 0.5, 0.7, 0.9, 1.5, 2.0)  # relative error of the model
STATED_MISMATCH = (0.1, 0.3, 0.5)  # the levels (both signs) the statements are judged at
MODEL_PARAMS = ("mass", "damping", "sensitivity")  # navigation's model constants
GRID_MODEL_PARAMS = ("inertia", "damping")
LINE_TRIPS = (1, 2)
POWER_STEPS = (0.1, 0.3)  # pu, at a random bus and time, unknown to the model
W_SCALES = (1.0, 3.0, 10.0)
POLY_POWER = 0.6  # sum_t (1 + t)^-1.2 < inf: l2, and not geometrically decaying
WEIGHT_DIRECTION_SEED = 11  # the fixed random direction of every weight perturbation
DIRECTIONS = ("deterministic", "sampled", "adversarial")


# --------------------------------------------------------------------------------------------
# the systems and their perturbations


class PolynomialDisturbance(nav.Navigation):
    """Navigation with ``w_t = disturbance_std N(0, I) (1 + t)^-0.6``: the same normal draw from the
    step key as ``nav.step``'s own, under a polynomial profile instead of ``exp(-decay t)``
    (``EnvParams`` has no field for it)."""

    name = "navigation_l2_polynomial"

    def step(self, key, state, action, params):
        t = state.t + 1
        w = nav.sample_disturbance(
            key, params.replace(disturbance_decay=0.0), t, (params.max_agents, nav.DISTURBANCE_DIM)
        )
        return nav.step(key, state, action, params, disturbance=w * (1.0 + t) ** -POLY_POWER)


def _row(group, param, size, label, params=None, static=None, profile=None, eps_magnitude=0.0, eps_direction=0.0):
    return dict(
        group=group,
        param=param,
        size=float(size),
        label=label,
        spec=dict(
            params=dict(params or {}),
            static=dict(static or {}),
            profile=profile,
            eps_magnitude=float(eps_magnitude),
            eps_direction=float(eps_direction),
        ),
    )


def _weight_rows(variant: str, directions: str) -> list[dict]:
    """Adversarial directions do not read the direction network: its perturbations are left out."""
    targets = ("magnitude", "direction") if variant == "mad_gnn" else ("direction",)
    rows = []
    for target in targets[:1] if directions == "adversarial" else targets:
        for eps in EPSILONS:
            rows.append(_row("weights", f"{target}_gnn", eps, f"{target} GNN eps {eps:g}", **{f"eps_{target}": eps}))
    return rows


def navigation_table(env: nav.EnvParams, variant: str, directions: str = "deterministic") -> list[dict]:
    rows = [_row("nominal", "", 0.0, "nominal")]
    for r in RADII:
        rows.append(_row("topology", "comm_radius", r, f"radius x{r:g}", {"comm_radius": r * env.comm_radius}))
    for p in DROPS:
        rows.append(_row("topology", "link_drop_prob", p, f"drop {p:g}", {"link_drop_prob": p}))
    rows.append(
        _row(
            "topology",
            "link_drop_prob_directed",
            0.5,
            "drop 0.5 (one direction)",
            {"link_drop_prob": 0.5},
            static={"link_drop_symmetric": False},
        )
    )
    rows += _weight_rows(variant, directions)
    for i, name in enumerate(MODEL_PARAMS + ("all",)):
        for d in MISMATCH:
            change = {
                f"nominal_{p}": (1.0 + d) * getattr(env, p)
                for j, p in enumerate(MODEL_PARAMS)
                if name == "all" or j == i
            }
            rows.append(_row("plant", name, d, f"nominal {name} {d:+.0%}", change))
    for s in W_SCALES:
        rows.append(_row("disturbance", "scale", s, f"w x{s:g}", {"disturbance_std": s * env.disturbance_std}))
    rows.append(_row("disturbance", "profile", 1.0, "w l2, (1+t)^-0.6", profile="l2_polynomial"))
    rows.append(_row("disturbance", "profile", 2.0, "w persistent", {"disturbance_decay": 0.0}))
    return rows


def power_grid_table(env: pg.PowerGridParams, variant: str, directions: str = "deterministic") -> list[dict]:
    rows = [_row("nominal", "", 0.0, "nominal")]
    for p in DROPS:
        rows.append(_row("topology", "link_drop_prob", p, f"drop {p:g}", {"link_drop_prob": p}))
    rows.append(
        _row(
            "topology",
            "link_drop_prob_directed",
            0.5,
            "drop 0.5 (one direction)",
            {"link_drop_prob": 0.5, "link_drop_symmetric": False},
        )
    )
    for r in GRID_RADII:
        rows.append(
            _row(
                "topology",
                "comm_radius",
                r,
                f"radius {r:g} (not the lines)",
                {"comm_radius": r},
                static={"comm_graph": "radius"},
            )
        )
    rows += _weight_rows(variant, directions)
    for k in LINE_TRIPS:
        rows.append(
            _row(
                "plant",
                "line_trips",
                k,
                f"{k} line{'s' if k > 1 else ''} tripped (plant only)",
                static={"num_line_trips": k},
            )
        )
    for size in POWER_STEPS:
        rows.append(
            _row("plant", "power_step", size, f"{size:g} pu power step (plant only)", static={"power_step": size})
        )
    rows.append(_row("plant", "generator_trip", 1, "generator trip (plant only)", static={"generator_trip": True}))
    for i, name in enumerate(GRID_MODEL_PARAMS + ("all",)):
        for d in MISMATCH:
            change = {f"nominal_{p}_scale": 1.0 + d for j, p in enumerate(GRID_MODEL_PARAMS) if name == "all" or j == i}
            rows.append(_row("plant", name, d, f"model {name} {d:+.0%}", change))
    for s in W_SCALES[1:]:
        rows.append(_row("disturbance", "scale", s, f"w x{s:g}", {"disturbance_std": s * env.disturbance_std}))
    rows.append(_row("disturbance", "profile", 2.0, "w persistent", {"disturbance_decay": 0.0}))
    return rows


def _nav_plant(system, state, action, params):
    """The plant's noise-free step: the nominal model with the plant's own constants."""
    exact = params.replace(nominal_mass=None, nominal_damping=None, nominal_sensitivity=None)
    return system.nominal_model(state, action, exact)


def _nav_nonlinear(prev, pred, info, params):
    """``(T,)``: some agent touched another or an obstacle, or had its speed clipped (where the plant
    leaves the linear regime that ``plant_gain`` describes)."""
    speed = jnp.linalg.norm(pred.agent_vel, axis=-1)  # after the clip, before w
    clipped = (speed >= params.max_speed * (1 - 1e-5)) & prev.agent_mask
    return jnp.any(clipped | (info.agent_collisions > 0) | info.obstacle_collisions, axis=-1)


def _grid_plant(system, state, action, params):
    u = jnp.asarray(action)[:, 0].astype(state.omega.dtype)
    u = jnp.where(jnp.isfinite(u) & state.agent_mask, u, 0.0)
    d, w = pg.plant_step(state, u, params)  # the plant's lines (tripped ones removed), M and D
    return state.replace(delta=d, omega=w, t=state.t + 1)


def _grid_keep(state):
    """What changes over an episode (the grid is the reset's)."""
    return {"delta": state.delta, "omega": state.omega, "t": state.t, "disturbance": state.disturbance}


def _grid_wrapped_norm(e, n: int):
    """``||e||`` of final error states ``(B, A, 2)`` of ``n`` buses with the angle differences wrapped
    into (-pi, pi]: a loop that lost synchronism and resynchronised with some buses 2 pi apart (a
    pole slip, the same operating point) has a large error state and a small wrapped one."""
    ang = np.asarray(e[:, :n, 0], np.float64)
    d = np.angle(np.exp(1j * (ang - ang[:, :1])))
    d = d - d.mean(axis=1, keepdims=True)
    return np.sqrt((d**2).sum(axis=1) + (np.asarray(e[:, :n, 1], np.float64) ** 2).sum(axis=1))


def _nav_odd(env) -> dict:
    return {
        k: getattr(env, k)
        for k in ("link_drop_prob", "nominal_mass", "nominal_damping", "nominal_sensitivity")
        if getattr(env, k) not in (0.0, None)
    }


def _grid_odd(env) -> dict:
    odd = {k: getattr(env, k) for k in ("link_drop_prob", "num_line_trips") if getattr(env, k) not in (0, 0.0)}
    odd.update(
        {k: getattr(env, k) for k in ("nominal_inertia_scale", "nominal_damping_scale") if getattr(env, k) != 1.0}
    )
    return odd


@dataclasses.dataclass(frozen=True)
class Setup:
    """What the experiment needs of one system beyond the protocol.

    ``table(env, variant, directions)``: its perturbations, nominal first. ``plant_model(system,
    state, action, params)``: the plant's noise-free step (the injected ``w_t`` is ``deviation(x_t) -
    deviation(plant(x_{t-1}, u_{t-1}))``). ``neutral``: for a field whose default is ``None``, its
    unperturbed value (what a spec that does not change it stacks). ``keep``: the part of the state
    that changes over an episode (rebuilt on the reset's). ``nonlinear``: the steps where the
    plant leaves the regime ``plant_gain`` describes. ``plant_gain(env, kp)``: Theorem 2's
    ``gamma(F)``, or ``None``. ``odd(env)``: training options under which the nominal loop would
    not be the run's own scenario. ``wrapped_norm(e_T (B, A, n), N)``: the final error's norm modulo
    the state's periodic coordinates (the grid's angles), or ``None``.
    """

    name: str
    system: NetworkSystem
    params_class: type
    stem: str
    default_ns: tuple
    default_steps: int
    model_params: tuple
    table: Callable
    plant_model: Callable
    odd: Callable
    neutral: dict = dataclasses.field(default_factory=dict)
    keep: Optional[Callable] = None
    nonlinear: Optional[Callable] = None
    plant_gain: Optional[Callable] = None
    profiles: dict = dataclasses.field(default_factory=dict)
    wrapped_norm: Optional[Callable] = None

    def default_params(self, max_agents: int):
        return self.system.with_max_agents(self.system.default_params(), max_agents)

    def system_for(self, profile):
        return self.system if profile is None else self.profiles[profile]


def _plant_gain_nav(env, kp):
    return plant_gain(env, kp)


SETUPS = {
    "navigation": Setup(
        name="navigation",
        system=nav.Navigation(),
        params_class=nav.EnvParams,
        stem="robustness",
        default_ns=(5, 20),
        default_steps=100,
        model_params=MODEL_PARAMS,
        table=navigation_table,
        plant_model=_nav_plant,
        odd=_nav_odd,
        neutral={f"nominal_{p}": (lambda env, p=p: getattr(env, p)) for p in MODEL_PARAMS},
        nonlinear=_nav_nonlinear,
        plant_gain=_plant_gain_nav,
        profiles={"l2_polynomial": PolynomialDisturbance()},
    ),
    "power_grid": Setup(
        name="power_grid",
        system=pg.PowerGrid(),
        params_class=pg.PowerGridParams,
        stem="robustness_power_grid",
        default_ns=(10, 20),
        default_steps=200,
        model_params=GRID_MODEL_PARAMS,
        table=power_grid_table,
        plant_model=_grid_plant,
        odd=_grid_odd,
        keep=_grid_keep,
        wrapped_norm=_grid_wrapped_norm,
    ),
}


def setup_of(env) -> Setup:
    for s in SETUPS.values():
        if isinstance(env, s.params_class):
            return s
    raise TypeError(f"no robustness setup for {type(env).__name__}; known: {[s.name for s in SETUPS.values()]}")


def perturbation_table(env, variant: str, directions: str = "deterministic") -> list[dict]:
    """Every perturbation of the experiment for the system of ``env``, nominal first: ``[{group,
    param, size, label, spec}]``. ``size`` is what "the perturbation" means in the group (the
    radius, the drop probability, eps, the model's relative error, the number of tripped lines, the
    disturbance scale); ``spec`` holds the parameter leaves it replaces (``params``), the static
    fields (``static``), a disturbance ``profile`` the parameters cannot express (or None) and
    ``eps_magnitude``/``eps_direction``."""
    return setup_of(env).table(env, variant, directions)


def spec_params(env, spec: dict):
    """The system parameters of a perturbation: ``env`` with its static fields and leaves replaced."""
    return dataclasses.replace(env, **spec["static"], **spec["params"])


def _static_key(spec: dict) -> tuple:
    return tuple(sorted(spec["static"].items())) + (("profile", spec["profile"]),)


def program_groups(rows: Sequence[dict]) -> list[list[int]]:
    """The rows of each program: one per distinct (static fields, profile), in order of appearance."""
    groups: dict[tuple, list[int]] = {}
    for i, r in enumerate(rows):
        groups.setdefault(_static_key(r["spec"]), []).append(i)
    return list(groups.values())


def stacked_leaves(env, specs: Sequence[dict], setup: Optional[Setup] = None) -> dict:
    """``{field: (C,) array}``: every leaf that some spec of the group changes, the others' at their
    unperturbed value (``Setup.neutral`` where the field's value is None)."""
    setup = setup_of(env) if setup is None else setup
    fields = sorted({f for s in specs for f in s["params"]})
    out = {}
    for f in fields:
        base = getattr(env, f)
        if base is None:
            base = setup.neutral[f](env)
        vals = [s["params"].get(f, base) for s in specs]
        dtype = bool if all(isinstance(v, (bool, np.bool_)) for v in vals) else jnp.float32
        out[f] = jnp.asarray(vals, dtype)
    return out


# --------------------------------------------------------------------------------------------
# weights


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
        eps = (
            eps_magnitude
            if names[:2] == ["magnitude", "gnn"]
            else eps_direction
            if names[:2] == ["direction", "gnn"]
            else 0.0
        )
        return x + eps * jnp.linalg.norm(x, 2) * g

    return jax.tree_util.tree_map_with_path(leaf, actor, directions)


# --------------------------------------------------------------------------------------------
# the closed loops (pure)


def adversarial_act(policy):
    """``act`` for ``rollout``: the policy's magnitude with ``D = -u_base / |u_base|`` (``|D| = 1``,
    opposite the base controller; 0 where ``u_base`` is 0)."""

    def act(params, carry, obs, key):
        carry, rec = policy.act(params, carry, obs, key, deterministic=True)
        ub = rec.u_base
        d = -ub / jnp.maximum(jnp.linalg.norm(ub, axis=-1, keepdims=True), 1e-12)
        u = (ub + rec.magnitude[:, None] * d) * obs.agent_mask[:, None]
        return carry, rec.replace(action=u, direction=d)

    return act


def _degree(adj):
    return jnp.maximum(adj.sum(0).max(), adj.sum(1).max())


def episode_fn(setup: Setup, system: NetworkSystem, policy, steps: int, directions: str = "deterministic"):
    """``episode(env_params, params, key, n) -> dict`` of one closed loop (``rollout``), pure.

    ``key`` fixes the start, the disturbance noise, the action noise and the link draws; two
    parameter values with one key are the same episode. Returns ``e (T+1, A, n)`` the error state,
    the MAD correction ``v = u - u_base (T, A, m)`` (the action itself for no-stability), the
    disturbance the policy saw ``w_seen (T, A, n)`` (``w_0`` first), the injected ``w (T, A, n)``
    (``deviation(x_t) - deviation(plant(x_{t-1}, u_{t-1}))``), the largest in- or out-degree of
    ``G_c`` at every step ``(T,)`` and ``nonlinear (T,)`` (``Setup.nonlinear``; False without one).
    """
    if directions not in DIRECTIONS:
        raise ValueError(f"directions must be one of {DIRECTIONS}, got {directions!r}")
    if directions == "adversarial" and policy.parts.magnitude is None:
        raise ValueError("adversarial directions replace D in u = u_base + M D: they need a MAD policy")
    act = adversarial_act(policy) if directions == "adversarial" else None
    keep = setup.keep or (lambda s: s)

    def restore(start, kept):
        return start.replace(**kept) if setup.keep else kept

    def episode(env, params, key, n):
        def kept(state, obs):
            return {
                "e": system.error_state(state, env),
                "w_seen": obs.disturbance,
                "degree": _degree(obs.adj),
                "state": keep(state),
            }

        traj, (obs0, state0) = rollout(
            system,
            env,
            policy,
            params,
            key,
            n,
            deterministic=directions == "deterministic",
            length=steps,
            act=act,
            extra=kept,
        )
        x = traj.extra
        first = lambda a, rest: jnp.concatenate([a[None], rest])
        e = first(system.error_state(state0, env), x["e"])
        w_seen = first(obs0.disturbance, x["w_seen"][:-1])  # what each action was taken on
        degree = first(_degree(obs0.adj), x["degree"][:-1])
        kept_all = jax.tree.map(first, keep(state0), x["state"])  # (T+1, ...)
        prev = jax.vmap(lambda k: restore(state0, k))(jax.tree.map(lambda a: a[:-1], kept_all))
        new = jax.vmap(lambda k: restore(state0, k))(jax.tree.map(lambda a: a[1:], kept_all))
        u = traj.record.action
        pred = jax.vmap(lambda s, a: setup.plant_model(system, s, a, env))(prev, u)
        dev = jax.vmap(lambda s: system.deviation(s, env))
        w = dev(new) - dev(pred)
        nonlinear = (
            setup.nonlinear(prev, pred, traj.info, env) if setup.nonlinear is not None else jnp.zeros((steps,), bool)
        )
        return dict(e=e, v=u - traj.record.u_base, w_seen=w_seen, w=w, degree=degree, nonlinear=nonlinear)

    return episode


def sweep_program(
    env, policy, steps: int, directions: str, specs: Sequence[dict], setup: Optional[Setup] = None, jit=jax.jit
):
    """``(run, leaves, eps_magnitude, eps_direction)`` for specs that share their static fields and
    profile: ``run(params, leaves, eps_m, eps_d, keys (B,), ns (B,)) -> dict of (C, B, ...)``, every
    spec of every episode in one program, vmapped over the stacked parameter leaves
    (``env.replace(**leaves)``) and the weight perturbations (the perturbed actor is built inside)."""
    setup = setup_of(env) if setup is None else setup
    key = _static_key(specs[0])
    if any(_static_key(s) != key for s in specs):
        raise ValueError("one program runs specs of one set of static fields and profile")
    base = dataclasses.replace(env, **specs[0]["static"])
    episode = episode_fn(setup, setup.system_for(specs[0]["profile"]), policy, steps, directions)
    unit_key = jax.random.PRNGKey(WEIGHT_DIRECTION_SEED)

    perturbed = any(s["eps_magnitude"] or s["eps_direction"] for s in specs)  # else the weights are the policy's

    def one_spec(params, leaves, eps_m, eps_d, keys, ns):
        p = base.replace(**leaves)
        actor = params["actor"]
        if perturbed:
            actor = perturb_weights(actor, weight_directions(actor, unit_key), eps_m, eps_d)
        return jax.vmap(episode, (None, None, 0, 0))(p, {"actor": actor}, keys, ns)

    run = jit(jax.vmap(one_spec, (None, 0, 0, 0, None, None)))
    eps_m = jnp.asarray([s["eps_magnitude"] for s in specs], jnp.float32)
    eps_d = jnp.asarray([s["eps_direction"] for s in specs], jnp.float32)
    return run, stacked_leaves(env, specs, setup), eps_m, eps_d


def run_rows(
    policy, actor, env, rows: Sequence[dict], steps: int, keys, ns, directions: str = "deterministic", jit=jax.jit
) -> dict:
    """Every row's episodes: ``{name: (C, B, ...)}``, one program per ``program_groups`` group."""
    setup = setup_of(env)
    parts = {}
    for idx in program_groups(rows):
        run, leaves, eps_m, eps_d = sweep_program(
            env, policy, steps, directions, [rows[i]["spec"] for i in idx], setup, jit
        )
        parts[tuple(idx)] = jax.device_get(run({"actor": actor}, leaves, eps_m, eps_d, keys, ns))
    order = np.argsort(np.concatenate([np.asarray(i) for i in parts]))
    return {k: np.concatenate([p[k] for p in parts.values()])[order] for k in next(iter(parts.values()))}


# --------------------------------------------------------------------------------------------
# Theorem 2's bound


def plant_gain(env: nav.EnvParams, kp: float, grid: int = 200_001) -> float:
    """``gamma(F)``: the l2 gain from the MAD correction ``v = u - u_base`` to ``e = [p - g, v]`` of
    the navigation plant pre-stabilised by ``u_base = K_p (g - p)`` (Assumption 1), without contacts
    and speed clipping, where it is linear (per agent and axis, ``e_t = A e_{t-1} + b v_{t-1}``):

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


def theorem2_bound(
    actor, actor_hat, max_degree, max_degree_hat, w_norm, gamma_f, config: PolicyConfig, action_dim: int = 2
) -> dict:
    """Theorem 2 for this policy, from the parameters: bounds on ``||v - v_hat||_2`` and ``||x - x_hat||_2``.

    The paper's proof, with the constants of this implementation:

        ||M - M_hat|| <= ||SSM(z) - SSM(z_hat)|| <= L_SSM ||z - z_hat|| <= L_SSM lemma ||w||   (Lemma 1)
        ||M_hat||     <= gamma(SSM) ||z_hat||    <= gamma(SSM) prod_k zeta_k ||w||          (Corollary 1)
        ||v - v_hat|| <= sqrt(m) (||M - M_hat|| + 2 ||M_hat||)       (|D_k| <= 1 per component: ||D||_2 <= sqrt m)
        ||x - x_hat|| <= gamma(F) ||v - v_hat||

    ``m`` is ``action_dim``. ``lemma``, ``zeta`` from ``magnitude_gnn_perturbation_terms`` (any graphs
    of maximum degree ``max_degree`` / ``max_degree_hat``: the two loops' graphs differ because their
    states do); ``L_SSM`` is the SSM's incremental gain (``ssm_lipschitz_bound``), the ``gamma(LRU)``
    of the first term; ``|min(||s||, m_max) - min(||s_hat||, m_max)| <= ||s - s_hat||``. The SSM is
    not perturbed. ``w_norm`` is ``||w||_2`` of the disturbance the policies saw (the same sequence in
    both loops: no model mismatch). ``gamma_f`` is ``plant_gain``: the last line holds while the
    plant is in its linear regime (no contact, no speed clipping); the first three hold always.
    With ``gamma_f = None`` (no plant gain known) ``x`` is None.
    """
    mag, mag_hat = actor["magnitude"], actor_hat["magnitude"]
    terms = magnitude_gnn_perturbation_terms(
        mag["gnn"], mag_hat["gnn"], max_degree, max_degree_hat, config.mag_self_loops, config.mag_gnn_heads
    )
    l_ssm, g_ssm = ssm_lipschitz_bound(mag["ssm"]), ssm_gain_bound(mag["ssm"])
    v_bound = math.sqrt(action_dim) * w_norm * (l_ssm * terms["lemma"] + 2.0 * g_ssm * terms["gain_hat"])
    return {
        "v": v_bound,
        "x": None if gamma_f is None else gamma_f * v_bound,
        "lemma": terms["lemma"],
        "gain_hat": terms["gain_hat"],
        "rho": terms["rho"],
        "zeta": terms["zeta"],
        "delta": terms["delta"],
        "ssm_lipschitz": l_ssm,
        "ssm_gain": g_ssm,
    }


# --------------------------------------------------------------------------------------------
# one policy: run and summarise


def l2(x, axes):
    return np.sqrt(np.sum(np.asarray(x, np.float64) ** 2, axis=axes))


def measure(
    policy,
    actor,
    env,
    ns: Sequence[int],
    steps: int,
    episodes: int,
    key,
    directions: str = "deterministic",
    rows: Sequence[dict] | None = None,
    jit=jax.jit,
) -> dict:
    """Run every perturbation of ``perturbation_table`` (or ``rows``) and summarise per (row, N).

    ``env``: the system's parameters (``EnvParams`` or ``PowerGridParams``), padded to ``max(ns)``.
    Returns ``{"rows": [...], "wall_s", "raw": {...}}``; ``raw`` holds per-episode arrays ``(C, B)``
    (rows x episodes, the N-major order of ``ns``) for the tests.
    """
    setup = setup_of(env)
    variant = policy.config.variant
    ns = [int(n) for n in ns]
    if not ns or min(ns) < 1 or max(ns) > env.max_agents:
        raise ValueError(f"team sizes must be in [1, max_agents={env.max_agents}], got {ns}")
    env = dataclasses.replace(env, episode_length=int(steps))
    rows = perturbation_table(env, variant, directions) if rows is None else list(rows)
    if rows[0]["group"] != "nominal":
        raise ValueError("the first perturbation must be the nominal loop")
    keys = jax.random.split(key, len(ns) * episodes)
    n_arr = jnp.repeat(jnp.asarray(ns, jnp.int32), episodes)
    t0 = time.perf_counter()
    out = run_rows(policy, actor, env, rows, steps, keys, n_arr, directions, jit)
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
    linear = ~nonlinear & ~nonlinear[:1]  # both loops stayed in the plant's linear regime

    bound = None
    if policy.parts.magnitude is not None:
        kp = base_gain(actor, policy.config)
        gamma_f = setup.plant_gain(env, kp) if setup.plant_gain is not None else None
        weights = [i for i, r in enumerate(rows) if r["group"] == "weights" and r["param"] == "magnitude_gnn"]
        deg = np.asarray(out["degree"]).max(axis=2)  # (C, B) the largest degree over the episode
        w_norm = l2(w_seen, (2, 3, 4))
        m = setup.system.spec(env).action_dim

        @jit
        def bounds_of(actor, eps, d0, d1, wn):  # per episode; with eps and with 0: the bound and its floor
            unit = weight_directions(actor, jax.random.PRNGKey(WEIGHT_DIRECTION_SEED))
            hat = perturb_weights(actor, unit, eps, 0.0)
            one = lambda h: jax.vmap(lambda a, b, c: theorem2_bound(actor, h, a, b, c, gamma_f, policy.config, m))(
                d0, d1, wn
            )
            return one(hat), one(actor)["v"]

        bound = {"gamma_f": gamma_f, "kp": kp, "rows": {}}
        for i in weights:
            b, floor = jax.device_get(
                bounds_of(
                    actor,
                    jnp.float32(rows[i]["spec"]["eps_magnitude"]),
                    jnp.asarray(deg[0]),
                    jnp.asarray(deg[i]),
                    jnp.asarray(w_norm[i], jnp.float32),
                )
            )
            bound["rows"][i] = {**b, "v_eps0": floor}  # the floor the bound keeps at eps = 0
            if gamma_f is not None:
                bound["rows"][i]["x_eps0"] = gamma_f * floor

    summary = []
    for i, r in enumerate(rows):
        for j, n in enumerate(ns):
            sl = slice(j * episodes, (j + 1) * episodes)
            ratio = e_t[i, sl, -1] / e_t[i, sl, 0]
            row = {
                "system": setup.name,
                "variant": variant,
                "N": n,
                "episodes": episodes,
                "group": r["group"],
                "param": r["param"],
                "size": r["size"],
                "label": r["label"],
                "dev_mean": float(dev[i, sl].mean()),
                "dev_median": float(np.median(dev[i, sl])),
                "dev_max": float(dev[i, sl].max()),
                "rel_dev_mean": float((dev[i, sl] / x_norm[0, sl]).mean()),
                "dev_v_mean": float(dev_v[i, sl].mean()),
                "linear_episodes": int(linear[i, sl].sum()),
                "dev_mean_linear": float(dev[i, sl][linear[i, sl]].mean()) if linear[i, sl].any() else None,
                "initial_mean": float(e_t[i, sl, 0].mean()),
                "final_mean": float(e_t[i, sl, -1].mean()),
                "final_max": float(e_t[i, sl, -1].max()),
                "final_ratio_max": float(ratio.max()),
                "converged_frac": float(np.mean(ratio < CONVERGED)),
                "finite": bool(np.isfinite(e_t[i, sl]).all()),
                "l2_gain_max": float(gain[i, sl].max()),
                "model_error_mean": float(model_error[i, sl].mean()),
            }
            if setup.wrapped_norm is not None:
                wrapped = setup.wrapped_norm(e[i, sl, -1], n) / e_t[i, sl, 0]
                row["converged_mod_2pi_frac"] = float(np.mean(wrapped < CONVERGED))
            if bound is not None and i in bound["rows"]:
                b = bound["rows"][i]
                row.update(
                    {
                        "bound_v_mean": float(np.mean(b["v"][sl])),
                        "bound_v_eps0_mean": float(np.mean(b["v_eps0"][sl])),
                        "bound_v_holds": bool(np.all(dev_v[i, sl] <= b["v"][sl])),
                        "lemma_mean": float(np.mean(b["lemma"][sl])),
                        "gain_hat_mean": float(np.mean(b["gain_hat"][sl])),
                        "ssm_lipschitz": float(np.mean(b["ssm_lipschitz"])),
                        "ssm_gain": float(np.mean(b["ssm_gain"])),
                        "rho": np.mean(b["rho"][sl], axis=0).tolist(),
                        "zeta": np.mean(b["zeta"][sl], axis=0).tolist(),
                        "delta": np.mean(b["delta"][sl], axis=0).tolist(),
                    }
                )
                if b.get("x") is not None:
                    row.update(
                        {
                            "bound_x_mean": float(np.mean(b["x"][sl])),
                            "bound_x_eps0_mean": float(np.mean(b["x_eps0"][sl])),
                            "bound_x_holds": bool(np.all(dev[i, sl] <= b["x"][sl])),
                            "bound_x_holds_linear": bool(np.all((dev[i, sl] <= b["x"][sl])[linear[i, sl]])),
                            "gamma_f": bound["gamma_f"],
                        }
                    )
            summary.append(row)
    raw = {
        "linear": linear,
        "dev": dev,
        "dev_v": dev_v,
        "e_t": e_t,
        "gain": gain,
        "bound": bound,
        "v_norm": l2(v, (2, 3, 4)),
        "w_seen_norm": l2(w_seen, (2, 3, 4)),
        "model_error": model_error,
        "degree": np.asarray(out["degree"]),
        "w_norm": l2(w_all, (2, 3, 4)),
    }
    return {"rows": summary, "wall_s": wall, "raw": raw}


# --------------------------------------------------------------------------------------------
# the statements


def _increasing(values) -> bool:
    return all(b > a for a, b in zip(values, values[1:]))


def _system_of(rows: list[dict]) -> str:
    return rows[0].get("system", "navigation") if rows else "navigation"


def sweeps(rows: list[dict], variant: str, n: int, stat: str = "dev_mean") -> dict:
    """Ordered ``[(size, deviation)]`` per sweep, starting from the nominal loop (size 0, or 1 for
    the radius and the disturbance scale), for the "deviation grows" statement. ``stat``: the
    deviation's mean over episodes, or ``"dev_median"``. The power grid's radius rows use another
    graph than the nominal loop's (``comm_graph="radius"``, not the lines): they are no sweep from it."""
    system = _system_of(rows)
    mine = [r for r in rows if r["variant"] == variant and r["N"] == n]
    nominal = [r[stat] for r in mine if r["group"] == "nominal"][0]

    def get(group, param, at):  # the sweep's points, with the nominal loop at size ``at``
        pts = {r["size"]: r[stat] for r in mine if r["group"] == group and r["param"] == param}
        return sorted({at: nominal, **pts}.items())

    out = {}
    if system == "navigation":
        radius = get("topology", "comm_radius", 1.0)
        out.update(
            {
                "radius shrinks": [(s, d) for s, d in radius if s <= 1][::-1],
                "radius grows": [(s, d) for s, d in radius if s >= 1],
            }
        )
    out.update(
        {"link drops": get("topology", "link_drop_prob", 0.0), "disturbance scale": get("disturbance", "scale", 1.0)}
    )
    for target in ("magnitude_gnn", "direction_gnn"):
        if any(r["param"] == target for r in mine):
            out[f"{target} weights"] = get("weights", target, 0.0)
    for p in SETUPS[system].model_params + ("all",):
        pts = get("plant", p, 0.0)
        out[f"model {p} under"] = [(-s, d) for s, d in pts if s <= 0][::-1]
        out[f"model {p} over"] = [(s, d) for s, d in pts if s >= 0]
    return out


def statements(rows: list[dict], ns: Sequence[int], variants: Sequence[str]) -> dict:
    """Check the experiment's statements on the measured rows; every entry says whether it holds."""
    system = _system_of(rows)
    out = {}
    for stat, what in (("dev_mean", ""), ("dev_median", " (median over episodes)")):
        grows = {}
        for variant in variants:
            for n in ns:
                for name, pts in sweeps(rows, variant, n, stat).items():
                    if name.startswith("model") and variant == "no_stability":
                        continue  # no-stability never reads w: its loop cannot see the model
                    if name.startswith("model"):
                        pts = [p for p in pts if abs(p[0]) <= max(STATED_MISMATCH) + 1e-9]
                    grows[f"{variant} N={n} {name}"] = {"points": pts, "holds": _increasing([d for _, d in pts])}
        out["deviation grows with the perturbation" + what] = {
            "holds": all(g["holds"] for g in grows.values()),
            "failing": [k for k, g in grows.items() if not g["holds"]],
            "sweeps": grows,
        }

    def stable(variant, group):
        sel = [r for r in rows if r["variant"] == variant and r["group"] in group]
        return sel, all(r["converged_frac"] == 1.0 and r["finite"] for r in sel)

    if "mad_gnn" in variants:
        sel, ok = stable("mad_gnn", ("nominal", "topology"))
        out["ours stays stable under every topology fault"] = {
            "holds": ok,
            "worst_final_ratio": max(r["final_ratio_max"] for r in sel),
            "not_converged": [f"N={r['N']} {r['label']}" for r in sel if r["converged_frac"] < 1.0],
        }
        bound_rows = [r for r in rows if "bound_v_holds" in r]
        if system == "navigation":
            out["measured deviation <= Theorem 2 bound (weights)"] = {
                "holds": all(r["bound_v_holds"] and r["bound_x_holds_linear"] for r in bound_rows),
                "holds_v": all(r["bound_v_holds"] for r in bound_rows),
                "holds_x_linear_episodes": all(r["bound_x_holds_linear"] for r in bound_rows),
                "holds_x_all_episodes": all(r["bound_x_holds"] for r in bound_rows),
                "linear_episodes": sum(r["linear_episodes"] for r in bound_rows),
                "episodes": len(bound_rows) * episodes_of(rows),
                "bound_over_measured_min": min(r["bound_x_mean"] / max(r["dev_mean"], 1e-30) for r in bound_rows),
                "note": "v = u - u_base: rigorous for any plant; x: rigorous on episodes where both loops stay "
                "contact-free and unclipped (gamma(F) is the linear plant's)",
            }
        elif bound_rows:
            out["measured ||v - v_hat|| <= Theorem 2 bound on it (weights)"] = {
                "holds": all(r["bound_v_holds"] for r in bound_rows),
                "episodes": len(bound_rows) * episodes_of(rows),
                "bound_over_measured_min": min(r["bound_v_mean"] / max(r["dev_v_mean"], 1e-30) for r in bound_rows),
                "note": "v = u - u_base: rigorous for any plant; the bound on ||x - x_hat|| needs gamma(F) of the "
                "grid under droop, which is not computed (nonlinear swing dynamics on a random grid)",
            }
        plant = [r for r in rows if r["variant"] == "mad_gnn" and r["group"] == "plant"]
        out["ours under model mismatch"] = mismatch_verdict(plant, SETUPS[system].model_params)
        slips = [
            r for r in rows if r["variant"] == "mad_gnn" and r.get("converged_mod_2pi_frac", 0) > r["converged_frac"]
        ]
        if any("converged_mod_2pi_frac" in r for r in rows):
            out["ours: episodes that converged only modulo 2 pi (pole slips)"] = {
                f"N={r['N']} {r['label']}": r["converged_mod_2pi_frac"] - r["converged_frac"] for r in slips
            }
        for what, params in (
            ("line trips", ("line_trips",)),
            ("sustained power steps and generator trips", ("power_step", "generator_trip")),
        ):
            faults = [r for r in plant if r["param"] in params]
            if faults:
                out[f"ours under {what} (w not in l_p)"] = {
                    "converged": {f"N={r['N']} {r['label']}": r["converged_frac"] for r in faults},
                    "finite": all(r["finite"] for r in faults),
                    "l2_gain_max": max(r["l2_gain_max"] for r in faults),
                    "final_ratio_max": max(r["final_ratio_max"] for r in faults),
                }
    if "no_stability" in variants:
        sel, ok = stable("no_stability", ("nominal", "topology"))
        out["no-stability does not stay stable"] = {
            "holds": not ok,
            "converged_frac_max": max(r["converged_frac"] for r in sel),
            "final_ratio_min": min(r["final_ratio_max"] for r in sel),
        }
    return out


def episodes_of(rows: list[dict]) -> int:
    return rows[0]["episodes"] if rows else 0


def mismatch_verdict(plant_rows: list[dict], model_params: Sequence[str] = MODEL_PARAMS) -> dict:
    """Per model constant: the mismatches at which every episode converged, and the largest |d|
    up to which all of them did (on both sides)."""
    out = {}
    for p in tuple(model_params) + ("all",):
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

        out[p] = {
            "stable_up_to_under": stable_up_to([s for s in ok if s < 0]),
            "stable_up_to_over": stable_up_to([s for s in ok if s > 0]),
            "failing": failing,
            "stated_levels_hold": all(ok.get(sg * d, True) for d in STATED_MISMATCH for sg in (-1, 1)),
        }
    out["holds_at_stated_levels"] = all(v["stated_levels_hold"] for v in out.values() if isinstance(v, dict))
    return out


# --------------------------------------------------------------------------------------------
# output


def _axes_style(axes, titles):
    for ax, (t, xl) in zip(axes.flat, titles):
        ax.set_title(t, fontsize=10)
        ax.set_xlabel(xl)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.25)


def plot(rows: list[dict], ns: Sequence[int], variants: Sequence[str], path: pathlib.Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    system = _system_of(rows)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    styles = {n: ls for n, ls in zip(ns, ("-", "--", ":", "-."))}

    def line(ax, variant, n, pts, label=None, **kw):
        pts = [(x, y) for x, y in pts if y > 0]  # the nominal loop's 0 has no place on a log axis
        if pts:
            x, y = zip(*pts)
            ax.plot(x, y, styles[n], color=kw.pop("color", COLOURS[variant]), marker="o", ms=3, label=label, **kw)

    def pick(variant, n, key, **where):
        return sorted(
            (r["size"], r[key])
            for r in rows
            if r["variant"] == variant
            and r["N"] == n
            and all(r[k] == v for k, v in where.items())
            and r.get(key) is not None
        )

    model_params = SETUPS[system].model_params
    for variant in variants:
        for n in ns:
            sw = sweeps(rows, variant, n)
            lab = f"{LABELS[variant]}, N={n}"
            if system == "navigation":
                line(axes[0, 0], variant, n, sorted(sw["radius shrinks"] + sw["radius grows"][1:]), lab)
            else:
                line(axes[0, 0], variant, n, pick(variant, n, "dev_mean", group="topology", param="comm_radius"), lab)
            line(axes[0, 1], variant, n, sw["link drops"], lab)
            for target in ("magnitude_gnn", "direction_gnn"):
                if f"{target} weights" in sw:
                    line(
                        axes[0, 2],
                        variant,
                        n,
                        sw[f"{target} weights"][1:],
                        f"{lab}, {target.split('_')[0]}",
                        alpha=1.0 if target == "magnitude_gnn" else 0.5,
                    )
            line(axes[1, 1], variant, n, sw["disturbance scale"], lab)
            if variant == "mad_gnn":
                if system == "navigation":
                    line(axes[0, 2], variant, n, pick(variant, n, "bound_x_mean"), f"Theorem 2 bound, N={n}", color="k")
                else:
                    line(
                        axes[0, 2],
                        variant,
                        n,
                        pick(variant, n, "dev_v_mean", group="weights", param="magnitude_gnn"),
                        f"{lab}: ||v - v̂||",
                        color="tab:cyan",
                    )
                    line(
                        axes[0, 2],
                        variant,
                        n,
                        pick(variant, n, "bound_v_mean"),
                        f"Theorem 2 bound on ||v - v̂||, N={n}",
                        color="k",
                    )
                line(
                    axes[1, 0],
                    variant,
                    n,
                    pick(variant, n, "final_max", group="plant", param="all"),
                    f"{lab}: all constants",
                )
                for p, c in zip(model_params, ("tab:green", "tab:purple", "tab:orange")):
                    line(
                        axes[1, 0],
                        variant,
                        n,
                        pick(variant, n, "final_max", group="plant", param=p),
                        f"N={n}: {p}" if n == ns[0] else None,
                        color=c,
                        alpha=0.7,
                    )
            line(axes[1, 2], variant, n, pick(variant, n, "final_max", group="topology", param="link_drop_prob"), lab)
    radius = (
        ("topology: communication radius", "radius (x nominal)")
        if system == "navigation"
        else ("topology: radius graph instead of the lines", "comm_radius")
    )
    _axes_style(
        axes,
        [
            radius,
            ("topology: link drops", "link_drop_prob"),
            ("weights: (dW, dB) = eps (||W||, ||B||)", "eps"),
            ("plant: model error in the observer", "relative error of the model"),
            ("disturbance: std scale", "scale"),
            ("final error under link drops", "link_drop_prob"),
        ],
    )
    for ax in (axes[0, 0], axes[0, 1], axes[0, 2], axes[1, 1]):
        ax.set_ylabel(r"$\|x - \hat x\|_2$ (mean over episodes)")
    axes[1, 0].set_ylabel(r"$\max \|\hat x_T\|$ over episodes")
    axes[1, 2].set_ylabel(r"$\max \|\hat x_T\|$ over episodes")
    if system == "navigation":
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
    lines = [
        header,
        "",
        "| variant | N | perturbation | ||x - x̂||₂ mean | rel. | final ||x̂_T|| mean / max | converged | "
        "||x̂||₂/||w||₂ max | bound ||x - x̂|| (Thm 2) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    if _system_of(rows) != "navigation":
        lines[-2] = lines[-2].replace("bound ||x - x̂|| (Thm 2)", "||v - v̂||₂ mean vs its bound (Thm 2)")
    for r in rows:
        if "bound_x_mean" in r:
            bound = (
                f"{r['bound_x_mean']:.3g} (at eps=0: {r['bound_x_eps0_mean']:.3g}; "
                f"{'holds' if r['bound_x_holds'] else 'VIOLATED'})"
            )
        elif "bound_v_mean" in r:
            bound = (
                f"{r['dev_v_mean']:.3g} <= {r['bound_v_mean']:.3g} (at eps=0: {r['bound_v_eps0_mean']:.3g}; "
                f"{'holds' if r['bound_v_holds'] else 'VIOLATED'})"
            )
        else:
            bound = ""
        conv = f"{r['converged_frac']:.0%}"
        if r.get("converged_mod_2pi_frac", 0) > r["converged_frac"]:
            conv += f" ({r['converged_mod_2pi_frac']:.0%} mod 2π)"
        lines.append(
            f"| {r['variant']} | {r['N']} | {r['label']} | {r['dev_mean']:.3g} | {r['rel_dev_mean']:.2g} | "
            f"{r['final_mean']:.2g} / {r['final_max']:.2g} | {conv} | {r['l2_gain_max']:.3g} | {bound} |"
        )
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


def trained(run_dir, setup: Setup, max_agents: int, seed_index: int = 0):
    """(variant, policy, actor params, env params, info) of a run's latest checkpoint, re-padded to
    ``max_agents`` (loading and the acting config come from the evaluation code)."""
    from experiments.common import run_label
    from mad_gnn.evaluate import actor_config, check_sizes
    from mad_gnn.run import load_run

    config, state, step = load_run(run_dir)
    if config.system != setup.name:
        raise ValueError(
            f"{run_dir} is a {config.system!r} run; this measurement is of {setup.name!r} (--system {config.system})"
        )
    check_sizes(config, [max_agents])
    if not 0 <= seed_index < config.num_seeds:
        raise ValueError(f"{run_dir} has {config.num_seeds} seed(s); --run-seed {seed_index} is out of range")
    env = setup.system.with_max_agents(config.env, max_agents)
    policy = make_policy(actor_config(config), setup.system.spec(env))
    actor = jax.tree.map(lambda x: x[seed_index], state.params["actor"])
    info = {
        "run": run_label(run_dir),
        "variant": config.variant,
        "train_n": config.num_agents,
        "update": step,
        "seed_index": seed_index,
    }
    return config.variant, policy, actor, env, info


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", choices=sorted(SETUPS), default="navigation")
    ap.add_argument(
        "--run",
        nargs="+",
        default=[],
        help="run directories (mad_gnn and/or no_stability); default: both policies untrained",
    )
    ap.add_argument("--run-seed", type=int, default=0, help="which seed of a multi-seed run")
    ap.add_argument("--ns", type=int, nargs="+", default=None, help="team sizes (navigation: 5 20; power grid: 10 20)")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps per episode (navigation: 100; power grid: 200, "
        "20 s: a 20-bus grid's slowest droop mode needs them)",
    )
    ap.add_argument(
        "--directions",
        choices=DIRECTIONS,
        default="deterministic",
        help="D = tanh(mu); sampled with the same noise in every loop of an episode; or (ours only) "
        "|D| = 1 opposite the base controller",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="experiments/results")
    ap.add_argument("--tag", default="", help="suffix of the output files")
    args = ap.parse_args(argv)
    setup = SETUPS[args.system]
    ns = list(setup.default_ns if args.ns is None else args.ns)
    steps = setup.default_steps if args.steps is None else args.steps
    out = pathlib.Path(args.out)
    k_init, k_episodes = jax.random.split(jax.random.PRNGKey(args.seed))
    A = max(ns)
    policies = {}
    try:
        if args.run:
            for run_dir in args.run:
                variant, policy, actor, env, info = trained(run_dir, setup, A, args.run_seed)
                if variant not in VARIANTS:
                    raise ValueError(f"{run_dir} is a {variant!r} run; this experiment compares {VARIANTS}")
                # the nominal loop has no link drops and the exact model: a run trained otherwise
                # would be measured against a baseline other than its own scenario
                odd = setup.odd(env)
                if odd:
                    raise ValueError(
                        f"{run_dir} was trained with {odd}; this experiment's nominal loop has no "
                        "link drops and the exact model, so it would not be that run's scenario"
                    )
                policies[variant] = (policy, actor, env, info)
        else:
            env = setup.default_params(A)
            for variant in VARIANTS if args.directions != "adversarial" else ("mad_gnn",):
                policy = make_policy(PolicyConfig(variant=variant), setup.system.spec(env))
                info = {"policy": "untrained", "init_key": f"split(PRNGKey({args.seed}))[0]"}
                policies[variant] = (policy, policy.init(k_init)["actor"], env, info)
    except ValueError as e:  # CheckpointError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows, meta = [], {}
    for variant, (policy, actor, env, info) in policies.items():
        if args.directions == "adversarial" and policy.parts.magnitude is None:
            print(f"{variant}: skipped (adversarial directions need a magnitude)")
            continue
        res = measure(policy, actor, env, ns, steps, args.episodes, k_episodes, args.directions)
        rows += res["rows"]
        meta[variant] = {**info, "wall_s": res["wall_s"], "scenario": dataclasses.asdict(env)}
        print(f"{variant}: {len(res['rows'])} rows in {res['wall_s']:.1f} s", flush=True)
    if not rows:
        print("error: nothing to measure (adversarial directions need a mad_gnn policy)", file=sys.stderr)
        return 2
    measured = sorted({r["variant"] for r in rows}, key=VARIANTS.index)
    verdicts = statements(rows, ns, measured)
    wall = time.perf_counter() - t0

    trained_runs = bool(args.run)
    stem = (
        setup.stem
        + ("_trained" if trained_runs else "")
        + ("" if args.directions == "deterministic" else f"_{args.directions}")
        + args.tag
    )
    what = "trained checkpoints" if trained_runs else "untrained policies (fresh policy.init)"
    if trained_runs:
        what += " (" + ", ".join(f"{v} update {m['update']}" for v, m in meta.items()) + ")"
    header = (
        f"# Robustness (Theorem 2), {setup.name}: {what}\n\n{args.episodes} episodes per N = {ns}, {steps} "
        f"steps, {args.directions} directions, seed {args.seed}. Deviation = ||x - x̂||₂ over the episode against "
        f"the nominal loop of the same episode; converged: ||x̂_T|| < {CONVERGED:g} ||x̂_0||."
    )
    if setup.name == "navigation":  # the header the navigation results have always had
        header = header.replace(f"Robustness (Theorem 2), {setup.name}:", "Robustness (Theorem 2):")
    else:
        header += (
            " Theorem 2's bound on ||x - x̂|| needs gamma(F) of the grid under droop, not available here: "
            "for the magnitude weights the bound on ||v - v̂|| (v = u - u_base, any plant) is reported. "
            "'mod 2π': episodes that converge once the angle differences are wrapped into (-π, π] (the "
            "grid lost synchronism and resynchronised with buses 2π apart, a pole slip; the droop base "
            "controller stabilises only while line angles stay under π/2)."
        )
    from experiments.common import machine, run_label

    argv = list(sys.argv[1:] if argv is None else argv)
    command = " ".join(run_label(a) if a in args.run else a for a in argv)  # runs by name, not a machine's path
    payload = {
        "system": setup.name,
        "what": what,
        "command": "python -m experiments.paper.robustness " + command,
        "ns": ns,
        "episodes": args.episodes,
        "steps": steps,
        "directions": args.directions,
        "seed": args.seed,
        "converged_if_final_over_initial_below": CONVERGED,
        "policies": meta,
        "statements": verdicts,
        "rows": rows,
        "wall_s": wall,
        "machine": machine(),
    }
    (out / f"{stem}.json").write_text(json.dumps(_jsonable(payload), indent=1))
    (out / f"{stem}.md").write_text(markdown(rows, _jsonable(verdicts), header))
    plot(
        rows,
        ns,
        measured,
        out / f"{stem}.png",
        f"Robustness (Theorem 2), {setup.name}, {what}, {args.directions} directions",
    )
    for name, v in verdicts.items():
        print(
            f"{name}: " + (("holds" if v["holds"] else "does NOT hold") if "holds" in v else json.dumps(_jsonable(v)))
        )
    print(f"wrote {out / stem}.json/.md/.png ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
