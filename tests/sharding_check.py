"""Run by test_ppo.test_sharded_sweep_equals_unsharded in a subprocess (the device count is fixed
at JAX start-up): trains 4 seeds in one program, with the seed axis sharded over every device
when there are several, and prints the results as JSON."""
import json

import jax
import numpy as np

import mad_gnn  # noqa: F401
from mad_gnn.ppo import make_trainer
from mad_gnn.run import seed_sharding
from tests.test_ppo import tiny

config = tiny(num_seeds=4, total_env_steps=8 * 25 * 2)
trainer = make_trainer(config)
keys = jax.random.split(jax.random.PRNGKey(0), 4)
init = jax.jit(jax.vmap(trainer.init))
run = jax.jit(jax.vmap(lambda s: trainer.run(s, config.num_updates)))


def summary(state, metrics):
    return {"returns": np.asarray(metrics["episode_return"]).tolist(),
            "params": np.concatenate([np.asarray(x).reshape(x.shape[0], -1) for x in jax.tree.leaves(state.params)], 1)[:, :200].tolist()}


state = init(keys)
sharding = seed_sharding(4)
if sharding is not None:
    state = jax.device_put(state, sharding)
out = {"devices": jax.device_count(), "sharding": str(jax.tree.leaves(state.params)[0].sharding),
       "all": summary(*run(state))}
print(json.dumps(out))
