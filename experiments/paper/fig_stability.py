"""The paper's stability figure (Fig. 1, ``fig:stability_comp``): ||x_t|| over time for N = 1..10.

``python -m experiments.paper.fig_stability [--system navigation|power_grid] [--ours RUN_DIR]
[--no-stability RUN_DIR] [--runs-dir DIR] [--steps 100] [--episodes 8] [--out experiments/results]``

``--system power_grid`` draws the same two panels for the power grid (``envs.power_grid``): synthetic
grids of N = 2..10 buses (``PowerGridParams`` defaults; a trained run's own grid parameters in the
trained panel), the error ``||e_t||`` of ``PowerGrid.error_state`` (each bus's angle error about
the centre of inertia and the equilibrium, and its frequency), and writes
``fig_stability_power_grid.png``, ``fig_stability_power_grid.json`` and ``fig_stability_power_grid.md``
(navigation's files are left alone). Its ``--runs-dir`` takes ``<dir>/power_grid_<variant>_n10_s3``
(``experiments.paper.power_grid.RUN_NAMES``).

``--runs-dir`` (``make paper-stability``) takes each trained policy not given by its own flag from
the paper run there, or from the checkpoint the repository ships for it (``experiments.paper.runs``).

For every team size N the closed loop runs ``--steps`` steps with the environment's decaying
disturbance on (``nav.step`` with ``disturbance=None`` samples ``w_t = std N(0, I) exp(-decay t)``,
the process the paper's eq. 1 adds; ``EnvParams.disturbance_std``/``disturbance_decay`` at the
scenario's values). The plotted quantity is the l2 norm of the stacked error state
``||[p - g, v]||`` over the N active agents (``nav.error_state`` zeroes padded slots), and each
curve is the **mean over ``--episodes`` episodes** of that norm.

* Top, untrained: freshly initialised ``mad_gnn`` (ours) and ``no_stability`` (ablation 1,
  InforMARL) policies, with **stochastic** actions: an untrained direction is random, and
  Corollary 1 says the MAD closed loop is stable whatever it is, so sampling is the honest test.
* Bottom, trained: the latest checkpoints of the given run directories (seed ``--run-seed`` of
  a multi-seed run), with **deterministic** actions (``y = mu``), as in ``mad_gnn.evaluate``.
  Policies trained at N=5 run at every N: the GNN variants' parameters do not depend on N, and
  the run's scenario is re-padded to ``max_agents = max(N)`` (the team size itself is data).

Both variants of a panel see the same episodes: the reset, the disturbance and the action
noise come from separate keys split off the same per-(N, episode) key. All (N, episode) pairs
of one variant run as one jitted, vmapped program. The y axis is logarithmic because the MAD
curves decay geometrically. Writes ``fig_stability.png``, ``stability.json`` and
``stability.md`` (initial and final norm, final/initial, ``sqrt(sum_t ||x_t||^2)``, all from the
episode-mean curve) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs import navigation as nav
from envs import registry
from mad_gnn.cli import prepare
from mad_gnn.policy import PolicyConfig, make_policy
from mad_gnn.rollout import states as episode_states

NAVIGATION = nav.Navigation()

VARIANTS = ("mad_gnn", "no_stability")
LABELS = {"mad_gnn": "ours (MAD-GNN)", "no_stability": "no stability (InforMARL)"}
CMAPS = {"mad_gnn": "Blues", "no_stability": "Reds"}
NS = tuple(range(1, 11))
SYSTEM_NS = {"navigation": NS, "power_grid": tuple(range(2, 11))}  # a one-bus grid has no lines
ERROR_LABELS = {"navigation": r"$\|[p - g, v]\|_2$", "power_grid": r"$\|[\tilde\delta, \omega]\|_2$"}
ERROR_TEXT = {
    "navigation": "||[p - g, v]|| over active agents",
    "power_grid": "||[delta - delta_COI - (delta* - delta*_COI), omega]|| over active buses (synthetic grids)",
}


# --------------------------------------------------------------------------------------------
# the computation (pure)


def rollout(policy, actor, env, key: jax.Array, num_agents, steps: int, deterministic: bool, system=NAVIGATION):
    """One episode (pure, jittable) of ``mad_gnn.rollout.states``: the state trajectory
    ``(steps + 1, ...)``, t = 0 first, the policy's ``ActionRecord`` of each step ``(steps, ...)``,
    the team reward of each step ``(steps,)`` and the system's ``info`` of each step."""
    states, traj = episode_states(system, env, policy, actor, key, num_agents, steps, deterministic)
    return states, traj.record, traj.team_reward, traj.info


def stability_norms(
    policy,
    params,
    env_params,
    ns: Sequence[int],
    steps: int,
    episodes: int,
    key: jax.Array,
    deterministic: bool,
    system=NAVIGATION,
) -> jax.Array:
    """``||e_t||`` for every team size, episode and time: ``(len(ns), episodes, steps + 1)``.

    ``env_params`` must have ``max_agents >= max(ns)``; its ``episode_length`` is set to ``steps``
    (the env never resets itself; ``done`` is only a flag, but the episode should say what it is).
    ``policy`` must be built for a scenario with the same ``max_agents`` (its carry is padded to it).
    One ``jit`` of a doubly vmapped scan: N is data, passed to the system's ``reset`` per environment.
    """
    ns = [int(n) for n in ns]
    if not ns or min(ns) < 1 or max(ns) > env_params.max_agents:
        raise ValueError(f"team sizes must be in [1, max_agents={env_params.max_agents}], got {ns}")
    if steps < 1 or episodes < 1:
        raise ValueError(f"steps and episodes must be >= 1, got {steps} and {episodes}")
    env = dataclasses.replace(env_params, episode_length=int(steps))

    def episode(actor, k, n):
        states = episode_states(system, env, policy, actor, k, n, steps, deterministic)[0]
        return jnp.linalg.norm(jax.vmap(lambda s: system.error_state(s, env))(states), axis=(-2, -1))

    run = jax.jit(jax.vmap(jax.vmap(episode, (None, 0, None)), (None, 0, 0)))
    keys = jax.random.split(key, (len(ns), episodes))
    return run({"actor": params["actor"]}, keys, jnp.asarray(ns, jnp.int32))


def stability_curves(
    policy, params, env_params, ns, steps, episodes, key, deterministic, system=NAVIGATION
) -> jax.Array:
    """Episode-mean ``||e_t||``: ``(len(ns), steps + 1)``, row i for team size ``ns[i]`` (Fig. 1)."""
    return stability_norms(policy, params, env_params, ns, steps, episodes, key, deterministic, system).mean(axis=1)


def summary(curve: np.ndarray) -> dict:
    """The table's numbers for one curve ``(steps + 1,)``."""
    curve = np.asarray(curve, np.float64)
    return {
        "initial": float(curve[0]),
        "final": float(curve[-1]),
        "ratio": float(curve[-1] / curve[0]),
        "l2_sum": float(np.sqrt(np.sum(curve**2))),
    }


# --------------------------------------------------------------------------------------------
# policies of the two panels


def untrained(variant: str, env_params, key: jax.Array, system=NAVIGATION):
    """(policy, params) of a freshly initialised policy of ``variant`` on ``env_params`` of ``system``."""
    policy = make_policy(PolicyConfig(variant=variant), system.spec(env_params))
    return policy, policy.init(key)


def default_env(system, max_agents: int):
    """The system's default scenario padded to ``max_agents`` (the untrained panel's)."""
    return system.default_params(max_agents=max_agents)


def trained(run_dir, max_agents: int, seed_index: int = 0, ns: Sequence[int] = NS, system_name: str = "navigation"):
    """(variant, policy, actor params, env params, info) of a run's latest checkpoint, re-padded to
    ``max_agents`` (loading and the acting config come from the evaluation code). The run must be
    of ``system_name``."""
    from mad_gnn.evaluate import actor_config, check_sizes
    from mad_gnn.run import load_run

    config, state, step = load_run(run_dir)
    if config.system != system_name:
        raise ValueError(f"{run_dir} is a {config.system!r} run; this figure is of {system_name!r} (--system)")
    check_sizes(config, list(ns))  # the centralized actor cannot change N
    if not 0 <= seed_index < config.num_seeds:
        raise ValueError(f"{run_dir} has {config.num_seeds} seed(s); --run-seed {seed_index} is out of range")
    system = config.network_system
    env = system.with_max_agents(config.env, max_agents)
    policy = make_policy(actor_config(config), system.spec(env))
    params = {"actor": jax.tree.map(lambda x: x[seed_index], state.params["actor"])}
    from experiments.common import run_label

    info = {
        "run": run_label(run_dir),
        "variant": config.variant,
        "train_n": config.num_agents,
        "update": step,
        "env_steps": int(step) * config.steps_per_update,
        "seed_index": seed_index,
    }
    return config.variant, policy, params, env, info


# --------------------------------------------------------------------------------------------
# output


def plot(panels: dict, ns: Sequence[int], path: pathlib.Path, ylabel: str = ERROR_LABELS["navigation"]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    names = list(panels)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 3.6 * len(names)), squeeze=False, sharex=True)
    shades = np.linspace(0.35, 1.0, len(ns))  # lighter for fewer agents
    for ax, name in zip(axes[:, 0], names):
        handles = []
        for variant, res in panels[name]["variants"].items():
            cmap = plt.get_cmap(CMAPS[variant])
            curves = np.asarray(res["curves"])
            for i, _ in enumerate(ns):
                ax.plot(np.arange(curves.shape[1]), curves[i], color=cmap(shades[i]), lw=1.2)
            handles.append(Line2D([], [], color=cmap(0.8), lw=2, label=LABELS[variant]))
        ax.set_yscale("log")
        ax.set_ylabel(f"{ylabel} (mean over episodes)")
        ax.set_title(panels[name]["title"])
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(handles=handles, title=f"N = {ns[0]}..{ns[-1]} (lighter = fewer)", fontsize=8, title_fontsize=8)
    axes[-1, 0].set_xlabel("t")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def markdown(panels: dict, ns: Sequence[int], header: str) -> str:
    lines = [header, ""]
    for name, panel in panels.items():
        lines += [
            f"## {panel['title']}",
            "",
            "| N | variant | initial | final | final/initial | sqrt(sum_t ||x_t||^2) |",
            "|---|---|---|---|---|---|",
        ]
        for i, n in enumerate(ns):
            for variant, res in panel["variants"].items():
                r = res["rows"][i]
                lines.append(
                    f"| {n} | {variant} | {r['initial']:.3g} | {r['final']:.3g} | {r['ratio']:.3g} | "
                    f"{r['l2_sum']:.3g} |"
                )
        lines.append("")
    return "\n".join(lines)


def _panel_variant(policy, params, env, ns, args, key, deterministic, info=None, system=NAVIGATION) -> dict:
    t0 = time.perf_counter()
    curves = np.asarray(
        jax.device_get(stability_curves(policy, params, env, ns, args.steps, args.episodes, key, deterministic, system))
    )
    res = {
        "curves": curves.tolist(),
        "rows": [dict(N=n, **summary(c)) for n, c in zip(ns, curves)],
        "deterministic": deterministic,
        "wall_s": time.perf_counter() - t0,
    }
    if info:
        res.update(info)
    return res


def main(argv=None) -> int:
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--system",
        default="navigation",
        choices=sorted(SYSTEM_NS),
        help="the network system (navigation: the paper's; power_grid: synthetic grids, N = 2..10)",
    )
    ap.add_argument("--ours", default=None, help="run directory of a trained mad_gnn policy")
    ap.add_argument(
        "--no-stability", dest="no_stability", default=None, help="run directory of a trained no_stability policy"
    )
    ap.add_argument(
        "--runs-dir",
        default=None,
        help="take the runs not given above from the paper runs here, else the shipped checkpoints",
    )
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--episodes", type=int, default=8, help="episodes per N (the curve is their mean)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the episodes and of the untrained parameters")
    ap.add_argument("--run-seed", type=int, default=0, help="which seed of a multi-seed run to load")
    ap.add_argument("--out", default="experiments/results")
    args = ap.parse_args(argv)
    system = registry.get(args.system)
    if args.runs_dir is not None and args.system == "navigation":
        from experiments.paper.runs import resolve

        args.ours = args.ours or resolve(args.runs_dir, "mad_gnn")
        args.no_stability = args.no_stability or resolve(args.runs_dir, "no_stability")
    elif args.runs_dir is not None:
        from experiments.paper.power_grid import RUN_NAMES

        found = {v: pathlib.Path(args.runs_dir) / RUN_NAMES[v] for v in VARIANTS}
        found = {v: d if (d / "config.json").exists() else None for v, d in found.items()}
        args.ours = args.ours or found["mad_gnn"]
        args.no_stability = args.no_stability or found["no_stability"]
    ns = list(SYSTEM_NS[args.system])
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    k_init, k_episodes = jax.random.split(jax.random.PRNGKey(args.seed))
    t0 = time.perf_counter()

    panels = {}
    env10 = default_env(system, max(ns))
    variants = {}
    for variant in VARIANTS:
        policy, params = untrained(variant, env10, k_init, system)
        variants[variant] = _panel_variant(
            policy, params, env10, ns, args, k_episodes, deterministic=False, system=system
        )
        print(f"untrained {variant}: {variants[variant]['wall_s']:.1f} s", flush=True)
    panels["untrained"] = {"title": "untrained policies (stochastic actions)", "variants": variants}

    runs = {"mad_gnn": args.ours, "no_stability": args.no_stability}
    variants = {}
    try:
        for expected, run_dir in runs.items():
            if not run_dir:
                continue
            variant, policy, params, env, info = trained(run_dir, max(ns), args.run_seed, ns, args.system)
            if variant != expected:
                raise ValueError(f"{run_dir} is a {variant!r} run, expected {expected!r}")
            variants[variant] = _panel_variant(policy, params, env, ns, args, k_episodes, True, info, system)
            print(
                f"trained {variant} ({run_dir}, update {info['update']}): {variants[variant]['wall_s']:.1f} s",
                flush=True,
            )
    except ValueError as e:  # CheckpointError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    if variants:
        panels["trained"] = {"title": "trained policies (deterministic actions)", "variants": variants}
    else:
        print("no run directories given (--ours / --no-stability): drawing the untrained panel only")
    wall = time.perf_counter() - t0

    title = "Stability (paper Fig. 1)" if args.system == "navigation" else f"Stability, {args.system}"
    trained_at = "".join(
        f" Trained {v}: {r['run']}, update {r['update']} ({r['env_steps']:,} env steps), seed {r['seed_index']}."
        for v, r in variants.items()
    )
    header = (
        f"# {title}\n\n{ERROR_TEXT[args.system]}, mean of {args.episodes} episodes "
        f"per N, {args.steps} steps, disturbance on, seed {args.seed}."
        + (trained_at if variants else " No trained runs given: untrained panel only.")
    )
    names = (
        ("fig_stability.png", "stability.md", "stability.json")
        if args.system == "navigation"
        else tuple(f"fig_stability_{args.system}.{ext}" for ext in ("png", "md", "json"))
    )
    figure, table, data = (out / name for name in names)
    plot(panels, ns, figure, ERROR_LABELS[args.system])
    table.write_text(markdown(panels, ns, header))
    from experiments.common import machine

    data.write_text(
        json.dumps(
            {
                "system": args.system,
                "ns": ns,
                "steps": args.steps,
                "episodes": args.episodes,
                "seed": args.seed,
                "statistic": "mean",
                "wall_s": wall,
                "machine": machine(),
                "panels": panels,
            },
            indent=2,
            default=str,
        )
    )
    print(markdown(panels, ns, header))
    print(f"wrote {figure}, {data}, {table} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
