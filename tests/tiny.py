"""The PPO tests' shared problem: 4 seeds of up to 3 agents in one compiled program."""
import jax.numpy as jnp

from envs.navigation import EnvParams
from mad_gnn.config import TrainConfig
from mad_gnn.run import programs


def tiny(**kw):
    """The mechanics tests' problem: 4 seeds of up to 3 agents, 8 episodes per update, 2 x 2 gradient
    steps. The mechanics tests (test_ppo, sharding_check) all run the one compiled program
    ``programs(TINY).segment(2)`` (2 updates), with the team sizes as data."""
    base = dict(num_agents=2, env=EnvParams(max_agents=3, num_obstacles=1), num_envs=8, num_minibatches=2,
                update_epochs=2, total_env_steps=8 * 25 * 2, checkpoint_every=2, num_seeds=4)
    base.update(kw)
    return TrainConfig(**base)


TINY = tiny()
# For the few programs that run for long (the learning tests): XLA:CPU's full optimisation, which
# compiles the 40-update trainer in 30 s instead of conftest's 22 s and runs it in 8 s instead of 26 s
RUN_LONG = {"xla_backend_optimization_level": 2, "xla_llvm_disable_expensive_passes": False}
RATIO_ROUNDING = 1e-3  # |ratio - 1| at the first minibatch: float32 rounding (test_first_ratios_are_one...)
SIZES = jnp.array([1, 2, 3, 2], jnp.int32)


def run_sweep(keys, sizes=SIZES, config=TINY):
    """(state, metrics) of 2 updates of ``len(keys)`` seeds in the shared compiled program."""
    _, init, segment = programs(config)
    state = init(keys, sizes)
    return segment(2)(state, jnp.arange(len(keys)))
