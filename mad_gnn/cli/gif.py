"""Drawings of one deterministic episode per team size for a trained run (companion of Fig. 1).

``mad-gnn gif --run RUN_DIR [--n 5 20] [--seed 0] [--steps T] [--out experiments/results]``

Writes ``<out>/episode_<prefix><variant>_n<N>.<ext>``, the system's own picture of the episode
(``NetworkSystem.draw_episode``), the initial state included: navigation draws the agents, goals
and obstacles as a GIF (``envs.render.save_gif``); the power grid the frequencies of every bus, as a
GIF drawn as they go and a PNG of the whole episode; any other system, by default, the norm of
each agent's error state over time. ``<prefix>`` is the system's (``power_grid_``; none for
navigation). Actions are deterministic (``y = mu``) and the disturbance is on, as in evaluation.
The scenario of each drawing is the run's, padded to exactly ``max_agents = N``, and the reset and
the disturbance come from keys that depend only on ``--seed``, so the same seed shows the same
episode (same start, same disturbance) for an "ours" and a "no-stability" run trained on the same
scenario. ``--steps`` defaults to the run's episode length.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

import jax

from mad_gnn.cli import prepare
from mad_gnn.rollout import states as rollout_states


def episode_states(
    policy, params, env_params, num_agents: int, steps: int, key: jax.Array, deterministic: bool = True, system=None
):
    """The state trajectory ``(steps + 1, ...)`` of one episode of ``system`` (default navigation),
    t = 0 first. The rollout is ``mad_gnn.rollout.states``, as the stability figure's, so the same
    key gives the same episode in both."""
    if system is None:
        from envs import registry

        system = registry.get("navigation")
    env = dataclasses.replace(env_params, episode_length=int(steps))
    run = jax.jit(lambda actor: rollout_states(system, env, policy, actor, key, num_agents, steps, deterministic)[0])
    return jax.device_get(run({"actor": params["actor"]}))


def write_episode(
    policy, params, env_params, num_agents: int, steps: int, key, stem, title: str = "", system=None
) -> list[str]:
    """One deterministic episode of ``policy`` at N = ``num_agents``, drawn by the system into
    ``<stem>.<ext>`` (``NetworkSystem.draw_episode``); the paths written."""
    if system is None:
        from envs import registry

        system = registry.get("navigation")
    states = episode_states(policy, params, env_params, num_agents, steps, key, system=system)
    env = dataclasses.replace(env_params, episode_length=int(steps))
    return system.draw_episode(states, env, num_agents, str(stem), title=title)


def write_episode_gif(
    policy, params, env_params, num_agents: int, steps: int, key, path, title: str = "", system=None
) -> str:
    """``write_episode`` into ``path`` (a ``.gif``); the GIF's path."""
    stem = str(path)[:-4] if str(path).endswith(".gif") else str(path)
    return next(
        p
        for p in write_episode(policy, params, env_params, num_agents, steps, key, stem, title, system)
        if p.endswith(".gif")
    )


def main(argv=None) -> int:
    prepare()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="run directory (runs/<name>)")
    ap.add_argument("--n", type=int, nargs="+", default=[5, 20])
    ap.add_argument("--seed", type=int, default=0, help="episode seed (same seed, same episode across runs)")
    ap.add_argument("--steps", type=int, default=None, help="steps per episode (default: the run's episode length)")
    ap.add_argument("--run-seed", type=int, default=0, help="which seed of a multi-seed run to load")
    ap.add_argument("--out", default="experiments/results")
    args = ap.parse_args(argv)

    from mad_gnn.evaluate import actor_config, check_sizes
    from mad_gnn.policy import make_policy
    from mad_gnn.run import load_run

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
        policy = make_policy(actor_config(config), system.spec(env))
        stem = out / f"episode_{system.run_prefix()}{config.variant}_n{n}"
        paths = write_episode(
            policy,
            params,
            env,
            n,
            steps,
            jax.random.PRNGKey(args.seed),
            stem,
            title=f"{config.variant}, N = {n}, update {step}",
            system=system,
        )
        print(f"wrote {' and '.join(paths)} ({args.run}, update {step}, seed {args.seed}, {steps} steps)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
