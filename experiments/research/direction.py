"""What return would a simple direction reach under the policy's own magnitude?

``python -m experiments.research.direction [--run DIR] [--n 5] [--episodes 256]``

The MAD action is ``u = u_base + M * D`` (paper, eq. ``policy_param``). This probe keeps the
policy's base controller and magnitude ``M`` (the initial parameters, or the latest checkpoint of
``--run``, first seed) and replaces its direction by a proportional-derivative rule,

    D = tanh(a (g - p) - b v + sigma * eps),   eps ~ N(0, I),

on the same episodes (starts and disturbances) for a small grid of ``(a, b, sigma)``. It prints the
mean team return beside that of the policy's own direction (deterministic and sampled) and of
``D = 0`` (the base controller alone). If a PD direction under the *same* ``M`` scores far above the
learned one, the return is limited by what the direction network learned, not by the magnitude.
Writes ``experiments/results/probe_direction.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import itertools

import jax
import jax.numpy as jnp
import numpy as np

import envs.navigation as nav
from experiments.common import write_json
from mad_gnn.cli import prepare
from mad_gnn.cli.flags import add_config_flags, config_overrides
from mad_gnn.config import TrainConfig
from mad_gnn.evaluate import actor_config
from mad_gnn.policy import make_policy
from mad_gnn.rollout import rollout
from mad_gnn.run import load_run
from mad_gnn.variants import policy_parts

NAVIGATION = nav.Navigation()


def make_episode(config: TrainConfig, num_agents: int):
    """``episode(params, key, pd) -> (team return, goal reach at the end, mean M, cos to goal)``.

    ``pd = (use_pd, a, b, sigma, stochastic_policy)``: with ``use_pd`` the direction is the PD rule;
    otherwise the policy's own (sampled when ``stochastic_policy``)."""
    env_params = config.env
    policy = make_policy(actor_config(config), nav.spec(env_params))

    def episode(params, key, pd):
        use_pd, a, b, sigma, stochastic = pd

        def act(params, carry, obs, k):
            k_act, k_pd = jax.random.split(k)
            # one sampled step: its record holds the deterministic direction too, tanh(mean)
            carry, rec = policy.act(params, carry, obs, k_act)
            own = jnp.where(stochastic, rec.direction, jnp.tanh(rec.mean))
            vel, rel = obs.agent_obs[:, 0:2], obs.agent_obs[:, 4:6]
            rule = jnp.tanh(a * rel - b * vel + sigma * jax.random.normal(k_pd, rel.shape))
            d = jnp.where(use_pd, rule, own) * obs.agent_mask[:, None]
            return carry, rec.replace(action=rec.u_base + rec.magnitude[:, None] * d)

        traj, _ = rollout(NAVIGATION, env_params, policy, params, key, num_agents, act=act)
        mode, rel = jnp.tanh(traj.record.mean), traj.obs.agent_obs[..., 4:6]
        cos = jnp.sum(mode * rel, -1) / (jnp.linalg.norm(mode, axis=-1) * jnp.linalg.norm(rel, axis=-1) + 1e-9)
        mask = traj.obs.agent_mask[0]
        n = mask.sum()
        return (
            traj.team_reward.sum(),
            (traj.info.goal_reached[-1] & mask).sum() / n,
            jnp.where(mask, traj.record.magnitude, 0.0).sum(-1) / n,
            jnp.where(mask, cos, 0.0).sum(-1) / n,
        )

    # the magnitude and cos traces (over t) are not needed by pd rules but come along for free
    return policy, jax.jit(jax.vmap(episode, in_axes=(None, 0, None)))


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", default=None, help="run directory; default: the initial policy of the default config")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", default=None)
    add_config_flags(ap)
    args = ap.parse_args(argv)
    overrides = config_overrides(args)

    if args.run:
        config, state, step = load_run(args.run)
        config = config.replace(**overrides)
        params = jax.tree.map(lambda x: x[0], state.params)
        where = f"{args.run}, update {step}, seed 0"
    else:
        config = TrainConfig(num_agents=args.n).replace(**overrides)
        policy = make_policy(actor_config(config), nav.spec(config.env))
        params, where = policy.init(jax.random.PRNGKey(0)), f"initial parameters (key 0) {overrides or ''}"
    if policy_parts(config.policy, nav.spec(config.env)).magnitude is None:
        ap.error(f"variant {config.variant!r} has no magnitude and base controller to keep")
    _, run = make_episode(config, args.n)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.episodes)

    rows = []

    def add(name, pd):
        ret, reach, mag, cos = jax.device_get(run(params, keys, tuple(jnp.asarray(v) for v in pd)))
        rows.append(
            {
                "direction": name,
                "return_mean": float(np.mean(ret)),
                "return_sem": float(np.std(ret) / np.sqrt(len(ret))),
                "goal_reach": float(np.mean(reach)),
                "magnitude_by_t": np.mean(mag, 0).round(3).tolist(),
                "cos_mean_to_goal_by_t": np.mean(cos, 0).round(3).tolist(),
            }
        )

    add("policy, deterministic", (False, 0.0, 0.0, 0.0, False))
    add("policy, sampled", (False, 0.0, 0.0, 0.0, True))
    add("D = 0 (base controller)", (True, 0.0, 0.0, 0.0, False))
    for (a, b), sigma in itertools.product(((3.0, 1.0), (5.0, 2.0), (10.0, 3.0)), (0.0, 1.0)):
        add(f"PD a={a:g} b={b:g} sigma={sigma:g}", (True, a, b, sigma, False))

    print(f"{where}: N={args.n}, {args.episodes} episodes (same starts and disturbances for every row)")
    print(f"mean magnitude by t (0, 1, 2, 5, 10, 24): {[rows[0]['magnitude_by_t'][t] for t in (0, 1, 2, 5, 10, 24)]}")
    print(f"{'direction':<28} {'return':>8} {'+-sem':>6} {'goal reach':>10}")
    for r in rows:
        print(f"{r['direction']:<28} {r['return_mean']:8.1f} {r['return_sem']:6.1f} {r['goal_reach']:10.2f}")
    path = write_json(
        "probe_direction", {"source": where, "n": args.n, "episodes": args.episodes, "rows": rows}, args.out
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
