"""The PPO tests' shared problem: 4 seeds of up to 3 agents in one compiled program."""
import jax.numpy as jnp
import numpy as np

from envs.navigation import EnvParams
from mad_gnn.config import TrainConfig
from mad_gnn.run import programs, train_run


def tiny(**kw):
    """The mechanics tests' problem: 4 seeds of up to 3 agents, 8 episodes per update, 2 x 2 gradient
    steps. The mechanics tests of test_ppo all run the one compiled program
    ``tiny_programs(TINY).segment(2)`` (2 updates, or fewer: its ``active`` is data), with the team sizes as data (sharding_check
    compiles the same config for 4 devices in a process of its own)."""
    base = dict(num_agents=2, env=EnvParams(max_agents=3, num_obstacles=1), num_envs=8, num_minibatches=2,
                update_epochs=2, total_env_steps=8 * 25 * 2, checkpoint_every=2, num_seeds=4)
    base.update(kw)
    return TrainConfig(**base)


TINY = tiny()
# For the programs that run for long: XLA:CPU's full optimisation instead of conftest's level 0. The
# 40-update learning trainer compiles in 30 s instead of 22 s and runs in 8 s instead of 26 s; the
# tiny segment, which test_ppo runs about 12 times, in 18 s instead of 12 s and 0.83 s instead of 2.5 s.
RUN_LONG = {"xla_backend_optimization_level": 2, "xla_llvm_disable_expensive_passes": False}
RATIO_ROUNDING = 1e-3  # |ratio - 1| at the first minibatch: float32 rounding (test_first_ratios_are_one...)
SIZES = jnp.array([1, 2, 3, 2], jnp.int32)


def tiny_programs(config=TINY):
    """``programs(config)`` as the PPO tests compile it (``RUN_LONG``), shared by all of them."""
    return programs(config, compiler_options=RUN_LONG)


def train_tiny(config, run_dir, **kw):
    """``train_run`` in the PPO tests' shared program (``tiny_programs``), quietly."""
    return train_run(config, run_dir, progress=False, compiler_options=RUN_LONG, **{"log": lambda s: None, **kw})


def run_sweep(keys, sizes=SIZES, config=TINY):
    """(state, metrics) of 2 updates of ``len(keys)`` seeds in the shared compiled program."""
    _, init, segment = tiny_programs(config)
    state = init(keys, sizes)
    return segment(2)(state, jnp.arange(len(keys)), np.int32(2))  # as train_run calls it: 2 of its 2 updates
