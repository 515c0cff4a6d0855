"""Short single-seed PPO runs that print how a setting learns (the probes of RESULTS.md, section 2).

``python -m experiments.research.learning '{"variant": "no_stability", "n": 5, "obst": 0, "shared_reward": false}'``

The argument is a JSON object of ``TrainConfig`` overrides (flat names, e.g. ``"policy.mag_out_dim"``)
plus ``n`` (team size, default 2), ``obst`` (obstacles, default 0) and ``updates`` (default 30).
Each run has 32 episodes per update, seed 0, and prints every third update's episode return,
approx. KL, clip fraction, mean magnitude, goal-reach rate and entropy.
"""

from __future__ import annotations

import json
import sys
import time

import jax
import numpy as np

from envs.navigation import EnvParams
from mad_gnn.cli import prepare
from mad_gnn.config import TrainConfig
from mad_gnn.ppo import make_train

KEYS = ("episode_return", "approx_kl", "clip_frac", "magnitude_mean", "goal_reach_rate", "entropy")


def main(argv=None):
    prepare()  # the safe XLA:CPU scheduler and the compilation cache, as the commands set them
    argv = sys.argv[1:] if argv is None else argv
    over = json.loads(argv[0]) if argv else {}
    n, obst, updates = over.pop("n", 2), over.pop("obst", 0), over.pop("updates", 30)
    config = TrainConfig(
        num_agents=n, env=EnvParams(max_agents=n, num_obstacles=obst), num_envs=32, total_env_steps=32 * 25 * updates
    ).replace(**over)
    t0 = time.perf_counter()
    _, metrics = jax.jit(make_train(config))(jax.random.PRNGKey(0))
    metrics = jax.tree.map(np.asarray, metrics)
    print(f"{argv[0] if argv else '{}'}: N={n}, {obst} obstacles, {updates} updates, {time.perf_counter() - t0:.0f} s")
    for k in KEYS:
        print(f"  {k:16s}", np.round(metrics[k][::3], 3))
    return 0


if __name__ == "__main__":
    sys.exit(main())
