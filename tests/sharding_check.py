"""Run by test_ppo's sharding tests in a subprocess (the device count is fixed at JAX start-up),
printing JSON.

* ``python -m tests.sharding_check``: 2 updates of the tests' 4-seed sweep (tests/tiny.py), with the
  seed axis sharded over every device. It runs one segment, so it compiles at conftest's level 0
  (faster to compile) rather than at the sweep's ``RUN_LONG``.
* ``python -m tests.sharding_check --policy-step``: the fast proxy: one vmapped policy step of 4
  seeds (the tiny problem's policy, every seed its own arbitrary parameters, team size and key), sharded over
  every device and on one device, in this process; the largest difference of their actions.
"""

import json
import sys

import jax
import numpy as np


def summary(state, metrics):
    """The returns and the first parameters of every seed, as lists (JSON)."""
    return {
        "returns": np.asarray(metrics["episode_return"]).tolist(),
        "params": np.concatenate([np.asarray(x).reshape(x.shape[0], -1) for x in jax.tree.leaves(state.params)], 1)[
            :, :2000
        ].tolist(),
    }


def policy_step():
    from envs import navigation as nav
    from mad_gnn.conformance import any_parameters
    from mad_gnn.policy import make_policy
    from mad_gnn.run import seed_sharding
    from tests.tiny import SIZES, TINY

    policy = make_policy(TINY.policy, nav.spec(TINY.env))
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    params = jax.vmap(lambda k: any_parameters(policy, k))(keys)  # quick to compile, unlike the init
    obs = jax.vmap(lambda k, n: nav.reset(k, TINY.env, n)[0])(keys, SIZES)
    step = jax.jit(jax.vmap(lambda p, o, k: policy.act(p, policy.initial_carry(), o, k)[1].action))
    one = np.asarray(step(params, obs, keys))
    sharding = seed_sharding(4)
    sharded = step(*jax.device_put((params, obs, keys), sharding))
    print(
        json.dumps(
            {
                "devices": jax.device_count(),
                "sharding": str(sharded.sharding),
                "max_abs_diff": float(np.abs(np.asarray(sharded) - one).max()),
                "max_abs_action": float(np.abs(one).max()),
            }
        )
    )


def main():
    if "--policy-step" in sys.argv[1:]:
        return policy_step()
    import mad_gnn  # noqa: F401
    from mad_gnn.run import programs, seed_sharding
    from tests.tiny import SIZES, TINY

    _, init, segment = programs(TINY)
    state = init(jax.random.split(jax.random.PRNGKey(0), 4), SIZES)
    sharding = seed_sharding(4)
    if sharding is not None:
        state = jax.device_put(state, sharding)
    state, metrics = segment(2)(
        state, jax.device_put(np.arange(4), sharding) if sharding is not None else np.arange(4), np.int32(2)
    )
    print(
        json.dumps(
            {
                "devices": jax.device_count(),
                "sharding": str(jax.tree.leaves(state.params)[0].sharding),
                **summary(state, metrics),
            }
        )
    )


if __name__ == "__main__":
    main()
