"""Compiled programs shared by the test modules of a worker: the PPO tests' problem (4 seeds of up
to 3 agents in one compiled program) and the navigation policies' initialisations."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from envs import navigation as nav
from envs.navigation import EnvParams
from mad_gnn.config import TrainConfig
from mad_gnn.policy import PolicyConfig, make_policy
from mad_gnn.run import programs, train_run

# The mechanics tests' policy: the MAD-GNN policy class at a smaller size (one attention layer, no
# hidden message layer, one magnitude-GNN layer, one-layer MLPs of 32). Checkpoints, resumes, sweeps
# and the pieces of the PPO loss do not depend on the sizes, and its programs compile about a
# quarter faster (docs/performance.md, "The test suite"). The learning tests train the default policy.
SMALL_POLICY = PolicyConfig(
    gnn_attention_layers=1, msg_hidden_layers=0, mag_gnn_features=(16,), actor_mlp=(32,), critic_mlp=(32,)
)


def policy_flags(policy: PolicyConfig = SMALL_POLICY) -> list[str]:
    """The command line's ``--policy.*`` flags for the fields of ``policy`` that differ from the
    defaults (a sequence as comma-separated ints, as ``mad_gnn.cli`` reads it)."""
    default = dataclasses.asdict(PolicyConfig())
    flags = []
    for name, value in dataclasses.asdict(policy).items():
        if value != default[name]:
            text = ",".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
            flags += ["--policy." + name.replace("_", "-"), text]
    return flags


def tiny_command_line(updates: int) -> list[str]:
    """``mad-gnn train`` flags of the command-line tests' tiny run: N = 2 without obstacles, 2 episodes
    per update, one gradient step, ``updates`` updates with a checkpoint after each, the
    ``SMALL_POLICY``, no progress bar."""
    flags = {
        "--n": 2,
        "--env.num-obstacles": 0,
        "--num-envs": 2,
        "--num-minibatches": 1,
        "--update-epochs": 1,
        "--total-env-steps": 2 * 25 * updates,
        "--checkpoint-every": 1,
    }
    return [x for k, v in flags.items() for x in (k, str(v))] + ["--no-progress", *policy_flags()]


def tiny(**kw):
    """The mechanics tests' problem: 4 seeds of up to 3 agents, 8 episodes per update, 2 x 2 gradient
    steps, the ``SMALL_POLICY``. The mechanics tests of test_ppo all run the one compiled program
    ``tiny_programs(TINY).segment(2)`` (2 updates, or fewer: its ``active`` is data), with the team sizes as data
    (sharding_check
    compiles the same config for 4 devices in a process of its own)."""
    base = dict(
        num_agents=2,
        env=EnvParams(max_agents=3, num_obstacles=1),
        num_envs=8,
        num_minibatches=2,
        update_epochs=2,
        total_env_steps=8 * 25 * 2,
        checkpoint_every=2,
        num_seeds=4,
        policy=SMALL_POLICY,
    )
    base.update(kw)
    return TrainConfig(**base)


TINY = tiny()
# For the programs that run for long: XLA:CPU's full optimisation instead of conftest's level 0
# (CPU seconds on the 2-core machine). The 40-update learning trainer compiles in 53 s instead of 24 s
# and runs in 13 s instead of 39 s; the 4-seed tiny segment, which test_ppo runs about 17 times, in
# 34 s instead of 21 s and 0.6 s instead of 2.4 s. The one-seed segment, which runs twice, stays at
# level 0.
RUN_LONG = {"xla_backend_optimization_level": 2, "xla_llvm_disable_expensive_passes": False}
RATIO_ROUNDING = 1e-3  # |ratio - 1| at the first minibatch: float32 rounding (test_first_ratios_are_one...)
SIZES = jnp.array([1, 2, 3, 2], jnp.int32)


def _options(seeds: int):
    return RUN_LONG if seeds > 1 else None


def tiny_programs(config=TINY, seeds=None):
    """``programs(config)`` as the PPO tests compile it for ``seeds`` (default ``config.num_seeds``)
    seeds, shared by all of them."""
    return programs(config, compiler_options=_options(config.num_seeds if seeds is None else seeds))


def train_tiny(config, run_dir, **kw):
    """``train_run`` in the PPO tests' shared program (``tiny_programs``), quietly."""
    return train_run(
        config, run_dir, progress=False, compiler_options=_options(config.num_seeds), **{"log": lambda s: None, **kw}
    )


def run_sweep(keys, sizes=SIZES, config=TINY):
    """(state, metrics) of 2 updates of ``len(keys)`` seeds in the shared compiled program."""
    _, init, segment = tiny_programs(config, len(keys))
    state = init(keys, sizes)
    return segment(2)(state, jnp.arange(len(keys)), np.int32(2))  # as train_run calls it: 2 of its 2 updates


# A navigation policy's parameters do not depend on the numbers of agents and obstacles (its networks
# are shared over agents and entities; only the centralized variants' and the MLP critic's are sized
# by N): ``make_policy(config, nav.spec(env)).init(key)`` gives the same arrays for every ``env``, bit
# for bit. Its init compiles for 10-20 s on XLA:CPU (some 30 random draws), so the tests initialise
# through one policy per configuration, which compiles that program once per xdist worker.
POLICY_ENV = EnvParams(max_agents=2, num_obstacles=1)


@functools.lru_cache(maxsize=None)
def _initialiser(config: PolicyConfig):
    if config.variant in ("centralized_actor", "mlp_critic"):
        raise ValueError(f"{config.variant}'s parameters are sized by the team: initialise its own policy")
    return make_policy(config, nav.spec(POLICY_ENV))


def fresh_params(config: PolicyConfig = PolicyConfig(), key=0):
    """``policy.init(key)`` of a navigation policy of ``config`` (any world), compiled once per worker."""
    return _initialiser(config).init(jax.random.PRNGKey(key) if isinstance(key, int) else key)


def cut_to(params, shapes):
    """The leading slices of ``params`` in the shapes of ``shapes`` (the same tree, e.g.
    ``jax.eval_shape(policy.init, key)``): a layer with fewer inputs or outputs is the wider one
    without its last ones, so a policy that differs from a shared one only in such widths (fewer
    magnitude outputs, no own observation or time input) needs no init of its own."""
    return jax.tree.map(lambda p, s: p[tuple(slice(0, n) for n in s.shape)], params, shapes)
