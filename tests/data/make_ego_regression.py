"""Records the ``policy.graph = "ego"`` regression values in ``ego_regression.npz``.

Recorded once, by the implementation of the ego graph that predates the scene graph mode (git:
94bdf0d), with ``python -m tests.data.make_ego_regression``. ``tests/test_networks.py`` checks that
the ego mode reproduces these outputs at the same parameters (``init(PRNGKey(0))``). Re-running it
now records the current outputs instead, which would make the test vacuous: don't.
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from envs import navigation as nav
from envs.navigation import EnvParams, reset, step
from mad_gnn.policy import PolicyConfig, make_policy

ENV = EnvParams(max_agents=4, num_obstacles=2, episode_length=6)
NUM_AGENTS = 3  # one padded slot
OUT = pathlib.Path(__file__).with_name("ego_regression.npz")


def record(variant, jit=False):
    """The episode's outputs; recorded eagerly (``jit=False``), the test replays them jitted."""
    # the defaults at 94bdf0d, where the outputs were recorded (K_p, the critic's input, the initial
    # magnitude and the mean bound changed since)
    policy = make_policy(
        PolicyConfig(
            variant=variant, kp=0.5, critic_time=False, critic_layer_norm=False, mag_init_scale=1.0, bound_mean=False
        ),
        nav.spec(ENV),
    )
    params = policy.init(jax.random.PRNGKey(0))
    obs, state = reset(jax.random.PRNGKey(1), ENV, NUM_AGENTS)
    carry = policy.initial_carry()
    act, value = (jax.jit(policy.act), jax.jit(policy.value)) if jit else (policy.act, policy.value)
    out = {"action": [], "log_prob": [], "mean": [], "magnitude": [], "value": []}
    for k in jax.random.split(jax.random.PRNGKey(2), ENV.episode_length):
        k_act, k_env = jax.random.split(k)
        carry, rec = act(params, carry, obs, k_act)
        out["value"].append(value(params, obs))
        for name in ("action", "log_prob", "mean", "magnitude"):
            out[name].append(getattr(rec, name))
        obs, state, *_ = step(k_env, state, rec.action, ENV)
    return {f"{variant}/{k}": np.asarray(jnp.stack(v)) for k, v in out.items()}


if __name__ == "__main__":
    arrays = {}
    for v in ("mad_gnn", "no_stability"):
        arrays.update(record(v))
    np.savez(OUT, **arrays)
    print(f"wrote {OUT}: {sorted(arrays)}")
