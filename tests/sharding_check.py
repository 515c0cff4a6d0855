"""Run by test_ppo.test_sharded_sweep_equals_unsharded in a subprocess (the device count is fixed
at JAX start-up): 2 updates of the tests' 4-seed sweep (tests/tiny.py), with the seed axis sharded over
every device, printed as JSON. It runs one segment, so it compiles at conftest's level 0 (faster to
compile) rather than at the sweep's ``RUN_LONG``."""
import json

import jax
import numpy as np


def summary(state, metrics):
    """The returns and the first parameters of every seed, as lists (JSON)."""
    return {"returns": np.asarray(metrics["episode_return"]).tolist(),
            "params": np.concatenate([np.asarray(x).reshape(x.shape[0], -1) for x in jax.tree.leaves(state.params)],
                                     1)[:, :2000].tolist()}


def main():
    import mad_gnn  # noqa: F401
    from mad_gnn.run import programs, seed_sharding
    from tests.tiny import SIZES, TINY

    _, init, segment = programs(TINY)
    state = init(jax.random.split(jax.random.PRNGKey(0), 4), SIZES)
    sharding = seed_sharding(4)
    if sharding is not None:
        state = jax.device_put(state, sharding)
    state, metrics = segment(2)(state, jax.device_put(np.arange(4), sharding) if sharding is not None else np.arange(4),
                                np.int32(2))
    print(json.dumps({"devices": jax.device_count(), "sharding": str(jax.tree.leaves(state.params)[0].sharding),
                      **summary(state, metrics)}))


if __name__ == "__main__":
    main()
