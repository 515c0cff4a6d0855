"""GIFs of one deterministic episode per team size for a trained run (companion of Fig. 1).

``mad-gnn gif --run RUN_DIR [--n 5 20] [--seed 0] [--steps T] [--out experiments/results]``

Writes ``<out>/episode_<variant>_n<N>.gif`` (``envs.render.save_gif``), the initial state
included. For a power-grid run (the run's ``config.system``) it writes
``<out>/episode_power_grid_<variant>_n<N>.gif``, the frequencies of every bus over the episode drawn
as they go (``envs.power_grid.save_gif``), and ``.png``, the whole episode's frequencies
(``envs.power_grid.plot_episode``), on the run's grid parameters (synthetic grids of N buses). Actions are deterministic (``y = mu``) and the disturbance is on, as in evaluation.
The scenario of each GIF is the run's, padded to exactly ``max_agents = N``, and the reset and
the disturbance come from keys that depend only on ``--seed``, so the same seed shows the same
episode (same start, same disturbance) for an "ours" and a "no-stability" run trained on the
same scenario. ``--steps`` defaults to the run's episode length.
"""
from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

import jax

from envs.navigation import Navigation
from mad_gnn.rollout import states as rollout_states

NAVIGATION = Navigation()


def episode_states(policy, params, env_params, num_agents: int, steps: int, key: jax.Array,
                   deterministic: bool = True, system=NAVIGATION):
    """The state trajectory ``(steps + 1, ...)`` of one episode of ``system``, t = 0 first.

    The rollout is ``mad_gnn.rollout.states``, as the stability figure's, so the same key gives the
    same episode in both.
    """
    env = dataclasses.replace(env_params, episode_length=int(steps))
    run = jax.jit(lambda actor: rollout_states(system, env, policy, actor, key, num_agents, steps, deterministic)[0])
    return jax.device_get(run({"actor": params["actor"]}))


def write_episode_gif(policy, params, env_params, num_agents: int, steps: int, key, path, title: str = "",
                      system=NAVIGATION) -> str:
    """One deterministic episode of ``policy`` at N = ``num_agents`` as a GIF at ``path`` (navigation:
    ``envs.render.save_gif``; the power grid: ``envs.power_grid.save_gif``, its frequencies)."""
    states = episode_states(policy, params, env_params, num_agents, steps, key, system=system)
    if system.name == "power_grid":
        from envs.power_grid import save_gif
    else:
        from envs.render import save_gif
    return save_gif(states, env_params, str(path), title=title)


def write_power_grid_episode(policy, params, env_params, num_agents: int, steps: int, key, stem,
                             title: str = "", system=None) -> tuple[str, str]:
    """One deterministic power-grid episode as ``<stem>.gif`` (animated) and ``<stem>.png`` (the
    frequencies of every bus over the whole episode), from one rollout."""
    from envs.power_grid import PowerGrid, plot_episode

    system = PowerGrid() if system is None else system
    states = episode_states(policy, params, env_params, num_agents, steps, key, system=system)
    env = dataclasses.replace(env_params, episode_length=int(steps))
    return (plot_episode(states, env, f"{stem}.gif", title=title),
            plot_episode(states, env, f"{stem}.png", title=title))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run directory (runs/<name>)")
    ap.add_argument("--n", type=int, nargs="+", default=[5, 20])
    ap.add_argument("--seed", type=int, default=0, help="episode seed (same seed, same episode across runs)")
    ap.add_argument("--steps", type=int, default=None, help="steps per episode (default: the run's episode length)")
    ap.add_argument("--run-seed", type=int, default=0, help="which seed of a multi-seed run to load")
    ap.add_argument("--out", default="experiments/results")
    args = ap.parse_args(argv)

    from mad_gnn.run import load_run
    from mad_gnn.evaluate import actor_config, check_sizes
    from mad_gnn.policy import make_policy

    try:
        config, state, step = load_run(args.run)
        check_sizes(config, args.n)
        if not 0 <= args.run_seed < config.num_seeds:
            raise ValueError(f"{args.run} has {config.num_seeds} seed(s); --run-seed {args.run_seed} is out of range")
    except ValueError as e:  # CheckpointError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
    params = {"actor": jax.tree.map(lambda x: x[args.run_seed], state.params["actor"])}
    steps = args.steps or config.env.episode_length
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    system = config.network_system
    for n in args.n:
        try:
            env = system.with_max_agents(config.env, n)
        except ValueError as e:  # e.g. a fixed grid (ieee39) has its own number of buses
            print(f"error: {e}", file=sys.stderr)
            return 2
        pcfg = actor_config(config)
        if pcfg.centralized_actor:
            pcfg = dataclasses.replace(pcfg, num_agents=n)
        policy = make_policy(pcfg, system.spec(env))
        key = jax.random.PRNGKey(args.seed)
        where = f"({args.run}, update {step}, seed {args.seed}, {steps} steps)"
        if config.system == "power_grid":
            stem = out / f"episode_power_grid_{config.variant}_n{n}"
            paths = write_power_grid_episode(policy, params, env, n, steps, key, stem,
                                             title=f"{config.variant}, {n} buses, update {step}", system=system)
            print(f"wrote {paths[0]} and {paths[1]} {where}")
            continue
        path = out / f"episode_{config.variant}_n{n}.gif"
        write_episode_gif(policy, params, env, n, steps, key, path, title=f"{config.variant}, N = {n},")
        print(f"wrote {path} {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
