"""GIFs of one deterministic episode per team size for a trained run (companion of Fig. 1).

``python -m experiments.gifs (--run RUN_DIR | --variant V [--runs-dir DIR]) [--n 5 20] [--seed 0] [--steps T]
[--out experiments/results]``

``--variant`` (``make paper-gifs``) takes the paper run of that variant in ``--runs-dir``, or the
checkpoint the repository ships for it (``experiments.paper``).

Writes ``<out>/episode_<variant>_n<N>.gif`` (``envs.render.save_gif``), the initial state
included. Actions are deterministic (``y = mu``) and the disturbance is on, as in evaluation.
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

import mad_gnn  # noqa: F401  (sets the XLA:CPU flag before JAX starts its backend)

import jax  # noqa: E402

from envs import navigation as nav  # noqa: E402
from experiments.fig_stability import rollout_states  # noqa: E402


def episode_states(policy, params, env_params: nav.EnvParams, num_agents: int, steps: int, key: jax.Array,
                   deterministic: bool = True):
    """The ``EnvState`` trajectory ``(steps + 1, ...)`` of one episode, t = 0 first.

    The rollout is ``experiments.fig_stability.rollout_states``, so the same key gives the same
    episode in both.
    """
    env = dataclasses.replace(env_params, episode_length=int(steps))
    run = jax.jit(lambda actor: rollout_states(policy, actor, env, key, num_agents, steps, deterministic))
    return jax.device_get(run({"actor": params["actor"]}))


def write_episode_gif(policy, params, env_params, num_agents: int, steps: int, key, path, title: str = "") -> str:
    """One deterministic episode of ``policy`` at N = ``num_agents`` as a GIF at ``path``."""
    from envs.render import save_gif

    states = episode_states(policy, params, env_params, num_agents, steps, key)
    return save_gif(states, env_params, str(path), title=title)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument("--run", help="run directory (runs/<name>)")
    which.add_argument("--variant", help="the paper run of this variant (see --runs-dir)")
    ap.add_argument("--runs-dir", default="runs", help="where make paper-runs trains (with --variant)")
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
        if args.variant:
            from experiments.paper import resolve

            args.run = resolve(args.runs_dir, args.variant)
            if args.run is None:
                return 0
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
    for n in args.n:
        env = dataclasses.replace(config.env, max_agents=n)
        pcfg = actor_config(config)
        if pcfg.centralized_actor:
            pcfg = dataclasses.replace(pcfg, num_agents=n)
        policy = make_policy(pcfg, nav.spec(env))
        path = out / f"episode_{config.variant}_n{n}.gif"
        write_episode_gif(policy, params, env, n, steps, jax.random.PRNGKey(args.seed), path,
                          title=f"{config.variant}, N = {n},")
        print(f"wrote {path} ({args.run}, update {step}, seed {args.seed}, {steps} steps)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
