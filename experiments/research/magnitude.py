"""How much authority the learned part of a trained MAD policy has over an episode.

``python -m experiments.research.magnitude --run experiments/checkpoints/mad_gnn_n5 [--n 5] [--episodes 100]``

Rolls out the run's seed ``--run-seed`` deterministically (disturbance on, as in evaluation) and
prints, per time step, the mean over episodes and active agents of the magnitude ``M_t``, of the
learned correction ``||u_t - u_base,t|| = M_t ||tanh(y_t)||``, of the base action ``||u_base,t||``
of the action ``||u_t||``, of the direction ``||D_t|| = ||tanh(y_t)||`` and of the share of agents
whose direction is saturated (``max_k |D_k| > 0.95``: only there does M bound what the policy
chose) (a no-stability run has no base action and no magnitude: its
``||u||`` is the comparison). Eq. (policy_param): ``u - u_base = |M(w)| tanh(y)``, and M is a
finite-gain operator of ``w``, so the correction fades as the disturbance does; this measures how
fast.

It also prints where the return is earned: per step, the team reward, the share of agents at
their goals and their mean distance to them after the step. Two runs evaluated with the same
``--seed`` see the same starts and disturbances, so the difference of their reward columns is the
difference of their returns, step by step. Writes ``--json`` if given.

``--magnitude-scale c`` deploys the trained policy with its magnitude scaled by ``c`` (the SSM's
output layers multiplied by ``c``: ``SSM`` is linear in them, so ``M = min(c ||SSM||, m_max)``,
still a finite-gain operator of ``w``). It asks whether the trained policy would earn more with
more authority than it learned to use.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs import navigation as nav
from experiments.paper.fig_stability import rollout
from mad_gnn.cli import prepare

SATURATED = 0.95  # |tanh(y_k)| above this: y_k > 1.83, where the direction has no room left


def scale_magnitude(actor: dict, c: float) -> dict:
    """``actor`` (``{"actor": {"magnitude": {"ssm": ...}, ...}}``) with the SSM's output layers
    (``nn3`` and the skip ``F``, ``mad_gnn.lru.StableSSM``) multiplied by ``c``, so ``SSM(z)``
    scales by exactly ``c``."""
    ssm = actor["actor"]["magnitude"]["ssm"]
    ssm = {**ssm, **{k: {"kernel": c * ssm[k]["kernel"]} for k in ("nn3", "skip")}}
    return {**actor, "actor": {**actor["actor"], "magnitude": {**actor["actor"]["magnitude"], "ssm": ssm}}}


def main(argv=None) -> int:
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True)
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--run-seed", type=int, default=0)
    ap.add_argument(
        "--magnitude-scale",
        type=float,
        default=1.0,
        help="deploy with M scaled by this factor (a variant with a magnitude; default 1)",
    )
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if not (args.magnitude_scale >= 0 and np.isfinite(args.magnitude_scale)):
        ap.error(f"--magnitude-scale must be finite and >= 0, got {args.magnitude_scale}")

    from mad_gnn.evaluate import actor_config
    from mad_gnn.policy import make_policy
    from mad_gnn.run import load_run

    config, state, step = load_run(args.run)
    env = dataclasses.replace(config.env, max_agents=max(args.n, config.env.max_agents))
    policy = make_policy(actor_config(config), nav.spec(env))
    actor = {"actor": jax.tree.map(lambda x: x[args.run_seed], state.params["actor"])}
    if args.magnitude_scale != 1.0:
        if "magnitude" not in actor["actor"]:
            ap.error(f"--magnitude-scale: {args.run} is a {config.variant} run, which has no magnitude")
        actor = scale_magnitude(actor, args.magnitude_scale)
    T = env.episode_length

    def episode(key):  # the episodes of the stability figure and the GIFs, keyed the same way
        states, rec, reward, info = rollout(policy, actor, env, key, args.n, T, deterministic=True)
        active = jnp.arange(env.max_agents) < args.n
        mean = lambda x: jnp.sum(jnp.where(active, x, 0.0), axis=-1) / args.n  # noqa: E731  (over agents, per t)
        dist = jnp.linalg.norm(states.agent_pos[1:] - states.goal_pos[1:], axis=-1)  # after each step, as rewarded
        return (
            mean(rec.magnitude),
            mean(jnp.linalg.norm(rec.action - rec.u_base, axis=-1)),
            mean(jnp.linalg.norm(rec.u_base, axis=-1)),
            mean(jnp.linalg.norm(rec.action, axis=-1)),
            mean(jnp.linalg.norm(rec.direction, axis=-1)),
            mean(jnp.max(jnp.abs(rec.direction), axis=-1) > SATURATED),
            reward,
            mean(info.goal_reached),
            mean(dist),
        )

    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)
    mag, corr, base, u, d_norm, d_sat, reward, reached, dist = (
        np.asarray(x).mean(0) for x in jax.jit(jax.vmap(episode))(keys)
    )
    print(
        f"{args.run} ({config.variant}, update {step}, seed {args.run_seed}), N={args.n}, "
        f"{args.episodes} deterministic episodes, disturbance on, M scaled by {args.magnitude_scale:g}; "
        f"return {reward.sum():.2f}"
    )
    print(
        "| t | M | ||u - u_base|| | ||u_base|| | ||u|| | ||D|| | D saturated | team reward | at goal | distance to goal |\n"  # noqa: E501
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    for t in range(T):
        print(
            f"| {t} | {mag[t]:.3f} | {corr[t]:.3f} | {base[t]:.3f} | {u[t]:.3f} | {d_norm[t]:.3f} | {d_sat[t]:.3f} | "
            f"{reward[t]:.2f} | {reached[t]:.3f} | {dist[t]:.3f} |"
        )
    if args.json:
        pathlib.Path(args.json).write_text(
            json.dumps(
                {
                    "run": str(args.run),
                    "update": step,
                    "n": args.n,
                    "episodes": args.episodes,
                    "seed": args.seed,
                    "run_seed": args.run_seed,
                    "magnitude_scale": args.magnitude_scale,
                    "return": float(reward.sum()),
                    "magnitude": mag.tolist(),
                    "correction": corr.tolist(),
                    "u_base": base.tolist(),
                    "u": u.tolist(),
                    "direction_norm": d_norm.tolist(),
                    "direction_saturated": d_sat.tolist(),
                    "team_reward": reward.tolist(),
                    "at_goal": reached.tolist(),
                    "goal_distance": dist.tolist(),
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
