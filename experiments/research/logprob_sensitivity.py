"""How sensitive is log pi of stored actions to small parameter changes? (diagnoses PPO's ratios)

Rolls out an untrained policy, perturbs either the magnitude (SSM/LRU/magnitude GNN) or the
direction parameters by ``--scale`` x N(0, 1), and prints quantiles of |log pi_new - log pi_old|
over all stored agent-steps, with the distribution of the magnitude M over the episode.
``python -m experiments.research.logprob_sensitivity --variant mad_gnn --n 2``
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from envs import navigation as nav
from envs.navigation import EnvParams, reset, step
from mad_gnn.cli import prepare
from mad_gnn.policy import PolicyConfig, make_policy


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", default="mad_gnn")
    ap.add_argument("--n", type=int, default=2)
    ap.add_argument("--obstacles", type=int, default=0)
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--scale", type=float, default=1e-3)
    ap.add_argument("--direction-clip", type=float, default=PolicyConfig.direction_clip)
    ap.add_argument("--mag-out-dim", type=int, default=PolicyConfig.mag_out_dim)
    ap.add_argument("--log-std-init", type=float, default=PolicyConfig.log_std_init)
    args = ap.parse_args(argv)
    env = EnvParams(max_agents=args.n, num_obstacles=args.obstacles)
    pol = make_policy(
        PolicyConfig(
            variant=args.variant,
            direction_clip=args.direction_clip,
            log_std_init=args.log_std_init,
            mag_out_dim=args.mag_out_dim,
        ),
        nav.spec(env),
    )
    params = pol.init(jax.random.PRNGKey(0))
    B, T = args.envs, env.episode_length
    obs, states = jax.vmap(reset, in_axes=(0, None, None))(jax.random.split(jax.random.PRNGKey(1), B), env, args.n)

    def env_step(c, k):
        states, obs, carry = c
        carry, rec = jax.vmap(pol.act, in_axes=(None, 0, 0, 0))(params, carry, obs, jax.random.split(k, B))
        nobs, states, *_ = jax.vmap(step, in_axes=(0, 0, 0, None))(jax.random.split(k, B), states, rec.action, env)
        return (states, nobs, carry), (obs, rec)

    _, (obs, recs) = jax.jit(
        lambda: jax.lax.scan(
            env_step, (states, obs, pol.initial_carry((B,))), jax.random.split(jax.random.PRNGKey(2), T)
        )
    )()
    resets = jnp.zeros((T,), bool).at[0].set(True)
    evaluate = jax.jit(
        lambda p: jax.vmap(pol.evaluate_sequence, in_axes=(None, 1, 1, None), out_axes=1)(p, obs, recs, resets)[0]
    )
    M = np.asarray(recs.magnitude)
    print(f"magnitude M quantiles (1, 10, 50, 90, 99%): {np.round(np.quantile(M, [0.01, 0.1, 0.5, 0.9, 0.99]), 4)}")
    print(f"median M by step: {np.round(np.median(M, axis=(1, 2)), 3)}")
    flat, tdef = jax.tree_util.tree_flatten_with_path(params["actor"])
    keys = jax.random.split(jax.random.PRNGKey(5), len(flat))
    for part in ("magnitude", "direction"):
        new = []
        for (path, x), k in zip(flat, keys):
            is_mag = jax.tree_util.keystr(path).startswith("['magnitude']")
            touch = (part == "magnitude") == is_mag and not jnp.iscomplexobj(x)
            new.append(x + (args.scale * jax.random.normal(k, x.shape)).astype(x.dtype) if touch else x)
        lr = np.abs(
            np.asarray(
                evaluate({"actor": jax.tree_util.tree_unflatten(tdef, new), "critic": params["critic"]}) - recs.log_prob
            )
        )
        print(
            f"perturb {part:9s} params: |log-ratio| quantiles (50, 90, 99, 100%): "
            f"{np.round(np.quantile(lr, [0.5, 0.9, 0.99, 1.0]), 4)}"
        )


if __name__ == "__main__":
    main()
