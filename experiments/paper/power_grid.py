"""Power-grid frequency control: training curves, a Table-1 comparison, stability under faults.

``python -m experiments.paper.power_grid [--runs-dir ~/runs] [--ours RUN] [--no-stability RUN]
[--sizes 10 50 100 200] [--episodes 100] [--episodes-large 10] [--fault-episodes 100]
[--out experiments/results]`` (``make power-grid-results PG_RUNS_DIR=~/runs``)

About 15 minutes on the 2-core Xeon with both cores busy training, half of it compiling: 32
programs, kept in JAX's persistent cache (``--cache-dir``), so a rerun on a newer checkpoint of the
same runs only runs them. At N = 200 one episode of a policy costs ~2 s, of the LQR ~3 s (its
400 x 400 Riccati equation), hence the fewer episodes above N = 50.

The two runs default to ``<runs-dir>/power_grid_mad_gnn_n10_s3`` and
``<runs-dir>/power_grid_no_stability_n10_s3``; each is read at its latest checkpoint (a run still
training is read where it is; the update and env steps used are reported), or both at ``--update``,
every training seed of it in one vmapped program.

* **Training curves**: the team return of the training batches (sampled actions) against env
  steps, mean ± std over seeds, both variants; ``power_grid_training.png`` and the compact curves
  in ``power_grid_training.json``.
* **A baseline from the power-systems literature**: the monotone per-bus controller of Cui, Shi,
  Zhang and Low (2022, "Reinforcement learning for optimal primary frequency control: a Lyapunov
  approach"), ``u_i = phi(u_base,i)`` with ``phi`` a stacked-ReLU function that is increasing and
  zero at zero (``envs.monotone.phi``), so ``u_i = -g(omega_i)`` with ``g`` increasing through the origin:
  stable by their Lyapunov argument for any parameters. One ``phi`` shared by every bus (so it
  transfers to any N), trained as they train it, by gradient descent through the swing dynamics,
  on the run's training grids (``train_monotone``, ``envs.monotone.fit``: the grid's reference
  controller ``monotone``; about a minute).
* **Comparison** (Table-1 style): ours, no-stability, the droop base controller alone
  (``u = u_base``), the monotone controller and the centralized LQR of the linearised grid (the grid's reference
  controller ``lqr``, ``envs.power_grid.lqr_gain`` solved per episode for that episode's grid; it
  reads every bus's state) on synthetic grids at
  each of ``--sizes`` (``--episodes`` episodes up to N = 50, ``--episodes-large`` above) and on
  the ieee39 instance (10 generators, ``--episodes``). Deterministic actions (``y = mu``), the
  disturbance on, evaluation seed 1234: the same episodes (grids, starts, disturbances) for every
  row, and the same as ``mad_gnn.evaluate.evaluate`` at one team size. Each size's scenario is
  padded to exactly N slots. Per row: the team return (mean over seeds of each seed's mean, ±
  std over seeds), the largest frequency deviation over buses and steps (Hz), the final error
  norm ``||e_T||`` (``PowerGrid.error_state``: centre-of-inertia angle errors and frequencies about
  the plant's equilibrium), and final/initial.
* **Faults** (synthetic N = 10, and ieee39's line trips), ours and no-stability, droop beside them
  where a fault reaches it: line trips (``num_line_trips`` 1, 2: static, one program each),
  communication faults (``link_drop_prob`` 0.3, 0.7, 1.0) and model mismatch
  (``nominal_inertia_scale`` 0.7, 1.3), the last two as leaves of one program vmapped over the
  parameter values (``jax.vmap(lambda v: f(params.replace(field=v)))``), nominal included. Per
  row: the share of episodes whose final error norm is below ``CONVERGED`` (5%) of the initial one,
  and the mean final/initial ratio. The link draws are nested (one uniform per link and step,
  dropped below p): a link down at 0.3 is down at 0.7. Droop reads neither the graph nor the
  model, so only the trips change it.

Writes ``power_grid.json``, ``power_grid.md`` (tables with machine and date),
``power_grid_training.{png,json}`` to ``--out`` and prints the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import pathlib
import sys
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import monotone
from envs import power_grid as pg
from mad_gnn.cli import prepare
from mad_gnn.rollout import NO_POLICY, rollout

SYSTEM = pg.PowerGrid()
VARIANTS = ("mad_gnn", "no_stability")
RUN_NAMES = {v: f"power_grid_{v}_n10_s3" for v in VARIANTS}
LABELS = {
    "mad_gnn": "ours (MAD-GNN)",
    "no_stability": "no stability",
    "droop": "droop alone (u_base)",
    "monotone": "monotone per-bus (Cui et al.)",
    "lqr": "centralized LQR",
}
COLOURS = {
    "mad_gnn": "tab:blue",
    "no_stability": "tab:red",
    "droop": "0.35",
    "monotone": "tab:purple",
    "lqr": "tab:green",
}
EVAL_SEED = 1234
CONVERGED = 0.05  # final ||e_T|| below this fraction of ||e_0||: the episode converged
DROPS = (0.3, 0.7, 1.0)
INERTIA_SCALES = (0.7, 1.3)
TRIPS = (1, 2)
FAULT_N = 10


# --------------------------------------------------------------------------------------------
# the reference controllers: the droop base controller alone, and the grid's own (envs.power_grid:
# PowerGrid.reference_controllers) "lqr" and "monotone" (Cui et al.'s, envs.monotone)

REFERENCES = SYSTEM.reference_controllers()
MONOTONE_STEPS, MONOTONE_BATCH, MONOTONE_LR, MONOTONE_SEED = monotone.STEPS, monotone.BATCH, monotone.LR, 0


def train_monotone(
    base_env,
    n: int = FAULT_N,
    steps: int = MONOTONE_STEPS,
    batch: int = MONOTONE_BATCH,
    lr: float = MONOTONE_LR,
    seed: int = MONOTONE_SEED,
    log=print,
) -> tuple[dict, list[float]]:
    """Fit ``envs.monotone.phi`` by Adam on the mean team cost of ``batch`` episodes per step, its
    gradient taken through the swing dynamics (``envs.monotone.fit``: deterministic episodes of the
    run's training grids at ``n`` buses, fresh ones every step, from a key apart from the
    evaluation's). Returns the parameters and the cost of each step's batch."""
    p, costs = monotone.fit(SYSTEM, jax.random.PRNGKey(seed), scenario(base_env, n), n, steps=steps, batch=batch, lr=lr)
    log(f"  monotone controller: batch cost {costs[0]:.3f} -> {costs[-1]:.3f} in {steps} steps")
    return p, costs


def reset_state(key, env, num_agents):
    """The state ``rollout(..., key, ...)`` starts from (its reset key is ``split(key)[0]``)."""
    return SYSTEM.reset(jax.random.split(key)[0], env, num_agents)[1]


def wrapped_norm(e, mask):
    """``||e||`` of an error state ``(A, 2)`` with the angle differences wrapped into [-pi, pi): a
    grid that lost synchronism and resynchronised with some buses 2 pi apart (a pole slip: the same
    operating point) has a large error state and a small wrapped one."""
    n = mask.sum()
    d = jnp.mod(e[:, 0] - e[0, 0] + jnp.pi, 2 * jnp.pi) - jnp.pi
    d = jnp.where(mask, d, 0.0)
    d = jnp.where(mask, d - d.sum() / n, 0.0)
    return jnp.sqrt((d**2).sum() + (jnp.where(mask, e[:, 1], 0.0) ** 2).sum())


def make_episode(controller: str = "policy", policy=None) -> Callable:
    """``episode(env, params, key, n) -> dict`` of one deterministic episode's scalars (pure):
    ``team_return``, the system's episode metrics (``max_freq_dev_hz``, ``final_error_norm``,
    ``mean_abs_control``), ``initial_error_norm`` (at the reset), ``error_ratio`` (final/initial)
    and ``wrapped_ratio`` (the same with the final angles taken modulo 2 pi, ``wrapped_norm``).

    ``controller``: ``"policy"`` (``policy`` acts deterministically on ``params``), ``"droop"`` (the
    base controller alone, ``u = u_base``), or a reference controller of the grid
    (``PowerGrid.reference_controllers``): ``"monotone"`` (``params`` its fitted ``phi``) or ``"lqr"``
    (the gain solved for the episode's own grid at its reset; ``params`` unused). The key fixes the
    grid, start and disturbance, whatever acts."""
    if controller not in ("policy", "droop", *REFERENCES):
        raise ValueError(f"controller must be policy, droop, {', '.join(REFERENCES)}, got {controller!r}")
    if controller == "policy" and policy is None:
        raise ValueError("controller 'policy' needs the policy")

    def episode(env, params, key, n):
        pol, p, act = policy, params, None
        if controller == "droop":
            pol, p, act = NO_POLICY, {}, lambda s: SYSTEM.base_controller(s, env)
        elif controller != "policy":
            ref = REFERENCES[controller]
            ctrl = params if ref.setup is None else ref.setup(params, reset_state(key, env, n), env)
            pol, p, act = NO_POLICY, {}, lambda s: ref.act(ctrl, s, env)
        traj, (_, start) = rollout(
            SYSTEM,
            env,
            pol,
            p,
            key,
            n,
            deterministic=True,
            controller=act,
            extra=lambda s, o: SYSTEM.error_state(s, env),
        )
        e0 = jnp.linalg.norm(SYSTEM.error_state(start, env))
        out = {"team_return": traj.team_reward.sum(), **SYSTEM.episode_metrics(traj.info, n), "initial_error_norm": e0}
        out["error_ratio"] = out["final_error_norm"] / e0
        out["wrapped_ratio"] = wrapped_norm(traj.extra[-1], start.agent_mask) / e0
        return out

    return episode


# XLA:CPU's backend optimisation costs more than it saves on the small grids: at N = 10 it compiles
# a policy's program in 20 s instead of 55 s and runs 100 episodes x 3 seeds in 9 s instead of 7 s;
# at N = 200 (10 episodes x 3 seeds) it takes 30 s to compile and 55 s to run against 21 s and 135 s
# (2-core Xeon, both cores busy with training). Droop's program runs in a second at any N.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
FAST_COMPILE_MAX_N = 50


def batch_size(episodes: int, chunk: int) -> int:
    """The largest divisor of ``episodes`` up to ``chunk``: ``lax.map`` then has no remainder batch,
    which it would compile as a second copy of the episode."""
    return max(d for d in range(1, min(chunk, episodes) + 1) if episodes % d == 0)


def run_episodes(
    episode,
    env,
    params,
    keys,
    n: int,
    stacked: bool,
    chunk: int = 64,
    settings: dict | None = None,
    timing: dict | None = None,
    fast_compile_max_n: int = FAST_COMPILE_MAX_N,
):
    """Numpy arrays ``(S, [C,] B)`` of ``episode`` over the B ``keys``: S seeds (``params`` leaves
    with a leading seed axis when ``stacked``, else S = 1) and, with ``settings`` (``{field: (C,)
    values}``, leaves of ``env``), C parameter sets, vmapped: ``env.replace(**values)``. One jit
    (the parameters, keys and values are its arguments, so a newer checkpoint reuses the program).
    ``timing``, if given, receives ``compile_s`` and ``run_s``. Up to ``fast_compile_max_n`` buses
    the program is compiled with ``FAST_COMPILE``."""
    settings = None if settings is None else {k: jnp.asarray(v, jnp.float32) for k, v in settings.items()}
    size = batch_size(len(keys), chunk)

    def one_seed(p, keys, settings):
        def over_episodes(e):
            return jax.lax.map(lambda k: episode(e, p, k, n), keys, batch_size=size)

        if settings is None:
            return over_episodes(env)
        return jax.vmap(lambda values: over_episodes(env.replace(**values)))(settings)

    if stacked:
        run = jax.vmap(one_seed, (0, None, None))
    else:

        def run(p, keys, settings):
            return jax.tree.map(lambda x: x[None], one_seed(p, keys, settings))

    t0 = time.perf_counter()
    lowered = jax.jit(run).lower(params, keys, settings)
    compiled = lowered.compile(FAST_COMPILE) if n <= fast_compile_max_n else lowered.compile()
    t1 = time.perf_counter()
    out = jax.device_get(compiled(params, keys, settings))
    if timing is not None:
        timing.update(compile_s=t1 - t0, run_s=time.perf_counter() - t1)
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def summarize(out: dict, n: int) -> dict:
    """One row from ``(S, B)`` arrays: the return's mean over seeds of each seed's mean and the std of
    those means (0 for one seed), the std over episodes, the other metrics' means over everything,
    and the share of converged episodes."""
    ret = out["team_return"]
    means = ret.mean(axis=-1)
    row = {
        "N": n,
        "seeds": int(ret.shape[0]),
        "episodes": int(ret.shape[-1]),
        "return_mean": float(means.mean()),
        "return_std_seeds": float(means.std()),
        "return_std_episodes": float(ret.std(axis=-1).mean()),
        "return_per_bus": float(means.mean() / n),
        "per_seed_return": [float(m) for m in means],
    }
    for k in ("max_freq_dev_hz", "final_error_norm", "initial_error_norm", "error_ratio", "mean_abs_control"):
        row[k] = float(out[k].mean())
    row["error_ratio_max"] = float(out["error_ratio"].max())
    row["converged"] = float((out["error_ratio"] < CONVERGED).mean())
    row["converged_mod_2pi"] = float((out["wrapped_ratio"] < CONVERGED).mean())
    return row


# --------------------------------------------------------------------------------------------
# runs


def load_variant(run_dir, update: int | None = None) -> dict:
    """A power-grid run's checkpoint (default the latest): config, the stacked actor params, update,
    env steps."""
    from mad_gnn.evaluate import actor_config
    from mad_gnn.run import load_run

    config, state, step = load_run(run_dir, update)
    if config.system != "power_grid":
        raise ValueError(f"{run_dir} is a {config.system!r} run, not a power_grid one")
    from experiments.common import run_label

    return {
        "run": run_label(run_dir),
        "config": config,
        "variant": config.variant,
        "pcfg": actor_config(config),
        "params": {"actor": state.params["actor"]},
        "update": int(step),
        "env_steps": int(step) * config.steps_per_update,
        "seeds": config.num_seeds,
        "total_env_steps": config.num_updates * config.steps_per_update,
        "train_n": config.num_agents,
    }


def policy_for(run: dict, env):
    from mad_gnn.policy import make_policy

    return make_policy(run["pcfg"], SYSTEM.spec(env))


def scenario(base_env, n: int, instance: str = "synthetic", **fields):
    """The run's grid parameters as an ``instance`` scenario of exactly ``n`` slots (ieee39: 10)."""
    env = dataclasses.replace(base_env, instance=instance, **fields)
    return SYSTEM.with_max_agents(env, n)


def eval_keys(episodes: int, seed: int = EVAL_SEED):
    """``mad_gnn.evaluate.evaluate``'s keys at one team size, so the rows are its episodes."""
    return jax.random.split(jax.random.PRNGKey(seed), episodes)


def comparison(
    runs: dict,
    base_env,
    sizes: Sequence[int],
    episodes_for: Callable[[int], int],
    ieee39_episodes: int,
    chunk: int = 64,
    log=print,
    fast_compile_max_n: int = FAST_COMPILE_MAX_N,
    monotone: dict | None = None,
) -> list[dict]:
    """Rows ``{instance, N, controller, ...summarize}`` for every size (synthetic) and ieee39; the
    monotone controller's rows where its parameters are given."""
    cases = [("synthetic", int(n), episodes_for(int(n))) for n in sizes]
    if ieee39_episodes > 0:
        cases.append(("ieee39", 10, ieee39_episodes))
    rows = []
    for instance, n, episodes in cases:
        env = scenario(base_env, n, instance)
        keys = eval_keys(episodes)
        for name in (*runs, "droop", *(("monotone",) if monotone is not None else ()), "lqr"):
            timing = {}
            if name in runs:
                out = run_episodes(
                    make_episode("policy", policy_for(runs[name], env)),
                    env,
                    runs[name]["params"],
                    keys,
                    n,
                    stacked=True,
                    chunk=chunk,
                    timing=timing,
                    fast_compile_max_n=fast_compile_max_n,
                )
            else:
                fast = 10**9 if name in ("droop", "monotone") else fast_compile_max_n
                out = run_episodes(
                    make_episode(name),
                    env,
                    monotone if name == "monotone" else {},
                    keys,
                    n,
                    stacked=False,
                    chunk=chunk,
                    timing=timing,
                    fast_compile_max_n=fast,
                )
            row = {"instance": instance, "controller": name, **summarize(out, n), **timing}
            rows.append(row)
            log(
                f"  {instance} N={n} {name}: return {row['return_mean']:.3f} ± {row['return_std_seeds']:.3f}, "
                f"max |df| {row['max_freq_dev_hz']:.4f} Hz, final ||e|| {row['final_error_norm']:.3g} "
                f"({episodes} episodes; compile {row['compile_s']:.0f} s, run {row['run_s']:.0f} s)"
            )
    return rows


def fault_cases() -> list[dict]:
    """Every fault row: ``{instance, fault, value, label, static: {...}, leaf: {...}}``, nominal first."""
    cases = [dict(instance="synthetic", fault="nominal", value=0.0, label="nominal", static={}, leaf={})]
    for p in DROPS:
        cases.append(
            dict(
                instance="synthetic",
                fault="link_drop_prob",
                value=p,
                label=f"link drops {p:g}",
                static={},
                leaf={"link_drop_prob": p},
            )
        )
    for s in INERTIA_SCALES:
        cases.append(
            dict(
                instance="synthetic",
                fault="nominal_inertia_scale",
                value=s,
                label=f"model inertia x{s:g}",
                static={},
                leaf={"nominal_inertia_scale": s},
            )
        )
    for k in TRIPS:
        cases.append(
            dict(
                instance="synthetic",
                fault="num_line_trips",
                value=k,
                label=f"{k} line trip(s)",
                static={"num_line_trips": k},
                leaf={},
            )
        )
    cases.append(dict(instance="ieee39", fault="nominal", value=0.0, label="ieee39 nominal", static={}, leaf={}))
    for k in TRIPS:
        cases.append(
            dict(
                instance="ieee39",
                fault="num_line_trips",
                value=k,
                label=f"ieee39, {k} line trip(s)",
                static={"num_line_trips": k},
                leaf={},
            )
        )
    return cases


def faults(
    runs: dict,
    base_env,
    episodes: int,
    chunk: int = 64,
    log=print,
    n: int = FAULT_N,
    cases=None,
    reuse: Sequence[dict] = (),
    monotone: dict | None = None,
) -> list[dict]:
    """Rows ``{instance, fault, value, label, controller, ...summarize}`` of ``cases`` (default
    ``fault_cases()``) at ``n`` buses (ieee39: its 10): the leaf faults of one instance in one
    program per controller (vmapped over the values, nominal included), each static one in its own;
    droop and the monotone controller (``monotone``: its parameters) only where nothing but a static
    fault changes them (they read their own bus alone). A nominal row whose episodes ``reuse``
    (comparison rows) already holds is taken from there instead of being run again."""
    keys = eval_keys(episodes)
    cases = fault_cases() if cases is None else cases
    done = {(r["instance"], r["N"], r["controller"], r["episodes"]): r for r in reuse}
    groups: dict = {}
    for c in cases:  # cases sharing an instance and static fields run in one program
        groups.setdefault((c["instance"], tuple(sorted(c["static"].items()))), []).append(c)
    rows = []
    for (instance, static), group in groups.items():
        size = 10 if instance == "ieee39" else n
        try:
            env = scenario(base_env, size, instance, **dict(static))
        except ValueError as e:  # e.g. more trips than the grid's lines off a spanning tree
            log(f"  {instance} {dict(static)}: skipped ({e})")
            rows += [{**_case(c), "controller": None, "skipped": str(e)} for c in group]
            continue
        for name in (*runs, "droop", *(("monotone",) if monotone is not None else ())):
            todo = [c for c in group if name in runs or not c["leaf"]]
            if not todo:
                continue
            known = done.get((instance, size, name, episodes))
            if known is not None and all(c["fault"] == "nominal" for c in todo):
                rows += [
                    {
                        **_case(c),
                        "controller": name,
                        **{k: v for k, v in known.items() if k not in ("instance", "controller")},
                    }
                    for c in todo
                ]
                continue
            timing = {}
            leaf_names = sorted({k for c in todo for k in c["leaf"]})
            settings = {k: [c["leaf"].get(k, getattr(base_env, k)) for c in todo] for k in leaf_names} or None
            if name in runs:
                ep, params, stacked = make_episode("policy", policy_for(runs[name], env)), runs[name]["params"], True
            else:
                ep, params, stacked = make_episode(name), monotone if name == "monotone" else {}, False
            out = run_episodes(
                ep, env, params, keys, size, stacked=stacked, chunk=chunk, settings=settings, timing=timing
            )
            for i, c in enumerate(todo):
                sl = out if settings is None else {k: v[:, i] for k, v in out.items()}
                row = {**_case(c), "controller": name, **summarize(sl, size), **timing}
                rows.append(row)
                log(
                    f"  {c['label']} {name}: converged {row['converged']:.0%} (mod 2 pi "
                    f"{row['converged_mod_2pi']:.0%}), final/initial "
                    f"{row['error_ratio']:.3g} (worst {row['error_ratio_max']:.3g}), return {row['return_mean']:.3f}"
                )
    return rows


def _case(c: dict) -> dict:
    return {k: c[k] for k in ("instance", "fault", "value", "label")}


# --------------------------------------------------------------------------------------------
# training curves


def training_curve(run_dir) -> dict:
    """Per update of a run's metrics.jsonl: env steps and each seed's ``episode_return`` (the last
    row logged for an update and seed: a resume re-logs the updates after its checkpoint)."""
    from mad_gnn import checkpoint as ckpt

    rows = ckpt.read_metrics(pathlib.Path(run_dir), ("update", "seed", "env_steps"))
    by = {}
    for r in rows:
        by[(r["update"], r["seed"])] = r
    updates = sorted({u for u, _ in by})
    seeds = sorted({s for _, s in by})
    keys = [k for k in ("episode_return", "max_freq_dev_hz", "final_error_norm") if rows and k in rows[-1]]
    from experiments.common import run_label

    curve = {"run": run_label(run_dir), "seeds": seeds, "update": [], "env_steps": [], **{k: [] for k in keys}}
    for u in updates:
        if not all((u, s) in by for s in seeds):
            continue  # an update not every seed logged (a segment cut short)
        curve["update"].append(u)
        curve["env_steps"].append(by[(u, seeds[0])]["env_steps"])
        for k in keys:
            curve[k].append([float(f"{by[(u, s)][k]:.4g}") for s in seeds])
    return curve


def plot_training(curves: dict, path: pathlib.Path, references: dict | None = None) -> None:
    """The team cost (minus the return) of the training batches against env steps, mean ± std over
    seeds, log scale (no-stability starts two orders of magnitude above ours); ``references``
    (``{"droop": return, "lqr": return}``) are drawn as dashed lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    lows = []
    for variant, c in curves.items():
        if not c["update"]:
            continue
        x = np.asarray(c["env_steps"]) / 1e3
        cost = -np.asarray(c["episode_return"], np.float64)
        mean, std = cost.mean(axis=1), cost.std(axis=1)
        lows.append(mean.min())
        ax.plot(
            x,
            mean,
            color=COLOURS[variant],
            marker="." if len(x) < 20 else None,
            label=f"{LABELS[variant]} ({len(c['seeds'])} seeds)",
        )
        ax.fill_between(x, np.maximum(mean - std, 0.5 * mean), mean + std, color=COLOURS[variant], alpha=0.25)
    for name, value in (references or {}).items():
        ax.axhline(-value, color=COLOURS[name], ls="--", lw=1, label=f"{LABELS[name]} (deterministic evaluation)")
    ax.set_yscale("log")
    ax.set_xlabel("env steps (thousands)")
    ax.set_ylabel("team cost per episode (− return)")
    ax.set_title("power grid, synthetic N = 10: training batches (sampled actions)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# report


def _pm(mean, std, digits=3):
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Power-grid frequency control",
        "",
        f"{result['date']}; {m['cpu_count']}-core {m['processor']} ({m['platform']}), jax {m['jax']}, "
        f"Python {m['python']}; {result['wall_s']:.0f} s in all.",
        "",
    ]
    for v, r in result["runs"].items():
        lines.append(
            f"- {LABELS[v]}: `{r['run']}`, update {r['update']} ({r['env_steps']:,} of "
            f"{r['total_env_steps']:,} env steps), {r['seeds']} seeds, trained at N = {r['train_n']}"
        )
    if result.get("monotone"):
        mono = result["monotone"]
        lines += [
            f"- {LABELS['monotone']}: `phi` trained by Adam through the swing dynamics, {mono['steps']} steps "
            f"of {mono['batch']} episodes at N = {mono['n']}; batch cost {mono['costs'][0]:.3f} -> "
            f"{mono['costs'][-1]:.3f}; slope at 0: {mono['slope_at_0']:.3f} (droop: 1)"
        ]
    lines += [
        "",
        "## Comparison",
        "",
        f"Deterministic actions, disturbance on, evaluation seed {EVAL_SEED}; the same episodes for every "
        "row. Return: mean over seeds of each seed's mean team return ± std over seeds (droop and LQR "
        "have no seeds). Max |Δf|: largest frequency deviation over buses and steps, mean over episodes. "
        "‖e_T‖: final error norm (mean), and its ratio to the initial one (mean).",
        "",
        "| grid | N | episodes | controller | return | return / bus | max abs Δf (Hz) | final ‖e_T‖ | ‖e_T‖ / ‖e_0‖ |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["comparison"]:
        ret = _pm(r["return_mean"], r["return_std_seeds"]) if r["controller"] in VARIANTS else f"{r['return_mean']:.3f}"
        lines.append(
            f"| {r['instance']} | {r['N']} | {r['episodes']} | {LABELS[r['controller']]} | {ret} | "
            f"{r['return_per_bus']:.4f} | {r['max_freq_dev_hz']:.4f} | {r['final_error_norm']:.3g} | "
            f"{r['error_ratio']:.3g} |"
        )
    lines += [
        "",
        "## Faults",
        "",
        f"N = {FAULT_N} (synthetic) and ieee39, {result['fault_episodes']} episodes per seed. Converged: "
        f"share of episodes (all seeds) with ‖e_T‖ < {CONVERGED:g} ‖e_0‖, in brackets where it differs "
        "with the final angles taken modulo 2π (a pole slip: the grid resynchronised with buses 2π apart); "
        "ratio: mean ‖e_T‖ / ‖e_0‖ (worst episode in brackets). Droop and the monotone controller read "
        "neither the graph nor the model: only trips change them.",
        "",
    ]
    fault_cols = [
        c
        for c in ("mad_gnn", "no_stability", "droop", "monotone")
        if any(r["controller"] == c for r in result["faults"])
    ]
    short = {"mad_gnn": "ours", "no_stability": "no stability", "droop": "droop", "monotone": "monotone"}
    lines += [
        "| fault | " + " | ".join(f"{short[c]}: converged | {short[c]}: ratio" for c in fault_cols) + " |",
        "|---|" + "---|---|" * len(fault_cols),
    ]
    by = {}
    for r in result["faults"]:
        by.setdefault(r["label"], {})[r["controller"]] = r
    for label, cells in by.items():
        if None in cells:
            lines.append(f"| {label} | skipped: {cells[None]['skipped']} |" + " |" * (2 * len(fault_cols) - 1))
            continue
        row = [label]
        for c in fault_cols:
            r = cells.get(c)
            if r is None:
                row += ["—", "—"]
                continue
            conv = f"{r['converged']:.0%}"
            if f"{r['converged_mod_2pi']:.0%}" != conv:
                conv += f" ({r['converged_mod_2pi']:.0%})"
            row += [conv, f"{r['error_ratio']:.3g} ({r['error_ratio_max']:.3g})"]
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs-dir", default=str(pathlib.Path.home() / "runs"))
    ap.add_argument("--ours", default=None, help=f"mad_gnn run (default <runs-dir>/{RUN_NAMES['mad_gnn']})")
    ap.add_argument(
        "--no-stability",
        dest="no_stability",
        default=None,
        help=f"no_stability run (default <runs-dir>/{RUN_NAMES['no_stability']})",
    )
    ap.add_argument(
        "--update",
        type=int,
        default=None,
        help="read both runs at this update's checkpoint (default: each run's latest)",
    )
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 50, 100, 200])
    ap.add_argument("--episodes", type=int, default=100, help="episodes per N up to 50, on ieee39 and per fault")
    ap.add_argument("--episodes-large", type=int, default=10, help="episodes per N above 50")
    ap.add_argument("--fault-episodes", type=int, default=None, help="episodes per fault (default --episodes)")
    ap.add_argument("--no-ieee39", action="store_true", help="leave the ieee39 rows out")
    ap.add_argument("--no-faults", action="store_true")
    ap.add_argument(
        "--monotone-steps",
        type=int,
        default=MONOTONE_STEPS,
        help="gradient steps of the monotone per-bus controller (0 leaves it out)",
    )
    ap.add_argument("--chunk", type=int, default=64, help="episodes per vectorised chunk (memory bound)")
    ap.add_argument(
        "--fast-compile-max-n",
        type=int,
        default=FAST_COMPILE_MAX_N,
        help="compile without XLA's backend optimisation up to this N (compiling dominates there)",
    )
    ap.add_argument(
        "--cache-dir",
        default=str(pathlib.Path.home() / ".cache" / "mad_gnn" / "xla-results"),
        help="JAX's persistent compilation cache: a rerun on a newer checkpoint compiles nothing ('' turns it off)",
    )
    ap.add_argument("--out", default="experiments/results")
    args = ap.parse_args(argv)
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    fault_episodes = args.episodes if args.fault_episodes is None else args.fault_episodes
    if min(args.sizes) < 1 or args.episodes < 1 or args.episodes_large < 1 or fault_episodes < 1:
        ap.error("sizes and episode counts must be >= 1")
    dirs = {
        "mad_gnn": args.ours or pathlib.Path(args.runs_dir) / RUN_NAMES["mad_gnn"],
        "no_stability": args.no_stability or pathlib.Path(args.runs_dir) / RUN_NAMES["no_stability"],
    }
    t_all = time.perf_counter()
    try:
        runs = {v: load_variant(d, args.update) for v, d in dirs.items()}
        for v, r in runs.items():
            if r["variant"] != v:
                raise ValueError(f"{r['run']} is a {r['variant']!r} run, expected {v!r}")
        curves = {v: training_curve(d) for v, d in dirs.items()}
    except ValueError as e:  # CheckpointError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    base_env = runs["mad_gnn"]["config"].env
    for v, r in runs.items():
        print(
            f"{v}: {r['run']}, update {r['update']} ({r['env_steps']:,} of {r['total_env_steps']:,} env steps), "
            f"{r['seeds']} seeds",
            flush=True,
        )

    t0 = time.perf_counter()
    mono, mono_info = None, None
    if args.monotone_steps > 0:
        mono, costs = train_monotone(
            base_env, n=runs["mad_gnn"]["train_n"], steps=args.monotone_steps, log=lambda s: print(s, flush=True)
        )
        slopes, thresholds = monotone.shape(mono)
        mono_info = {
            "steps": args.monotone_steps,
            "batch": MONOTONE_BATCH,
            "lr": MONOTONE_LR,
            "n": runs["mad_gnn"]["train_n"],
            "costs": [round(c, 5) for c in costs],
            "slopes": np.asarray(slopes).tolist(),
            "thresholds": np.asarray(thresholds).tolist(),
            "slope_at_0": float(np.asarray(slopes)[:, 0].mean()),
            "wall_s": time.perf_counter() - t0,
        }
    table = comparison(
        runs,
        base_env,
        args.sizes,
        lambda n: args.episodes if n <= 50 else args.episodes_large,
        0 if args.no_ieee39 else args.episodes,
        chunk=args.chunk,
        log=lambda s: print(s, flush=True),
        fast_compile_max_n=args.fast_compile_max_n,
        monotone=mono,
    )
    t_table = time.perf_counter() - t0
    t0 = time.perf_counter()
    fault_rows = (
        []
        if args.no_faults
        else faults(
            runs,
            base_env,
            fault_episodes,
            chunk=args.chunk,
            log=lambda s: print(s, flush=True),
            reuse=table,
            monotone=mono,
        )
    )
    t_faults = time.perf_counter() - t0

    from experiments.common import machine

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    refs = {
        r["controller"]: r["return_mean"]
        for r in table
        if r["instance"] == "synthetic"
        and r["N"] == runs["mad_gnn"]["train_n"]
        and r["controller"] in ("droop", "monotone", "lqr")
    }
    plot_training(curves, out / "power_grid_training.png", refs)
    (out / "power_grid_training.json").write_text(json.dumps(curves))
    result = {
        "date": datetime.date.today().isoformat(),
        "machine": machine(),
        "runs": {
            v: {k: r[k] for k in ("run", "update", "env_steps", "total_env_steps", "seeds", "train_n")}
            for v, r in runs.items()
        },
        "eval_seed": EVAL_SEED,
        "converged_threshold": CONVERGED,
        "sizes": args.sizes,
        "episodes": args.episodes,
        "episodes_large": args.episodes_large,
        "fault_episodes": fault_episodes,
        "monotone": mono_info,
        "comparison": table,
        "faults": fault_rows,
        "wall_s": time.perf_counter() - t_all,
        "wall_s_comparison": t_table,
        "wall_s_faults": t_faults,
    }
    (out / "power_grid.json").write_text(json.dumps(result, indent=1))
    md = markdown(result)
    (out / "power_grid.md").write_text(md)
    print(md)
    print(
        f"wrote {out / 'power_grid.json'}, {out / 'power_grid.md'}, {out / 'power_grid_training.png'}, "
        f"{out / 'power_grid_training.json'} ({result['wall_s']:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
