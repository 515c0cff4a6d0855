"""Evaluation of trained parameters on any team size, as one vmapped program.

Every (team size, episode) pair is one environment of a padded scenario with ``max_agents =
max(sizes)``: the team size is data, so all sizes share one compiled program. Actions are
deterministic (``y = mu``) and the disturbance is on, as in the paper's Table 1. Episodes run in
chunks (``lax.map`` with ``batch_size``, ``episodes_per_batch``), which bounds memory at large N and
keeps each batch's graph work where it runs fastest.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from envs.system import ReferenceController
from mad_gnn.config import TrainConfig
from mad_gnn.policy import make_policy
from mad_gnn.rollout import NO_POLICY, graph_overflow
from mad_gnn.rollout import rollout as run_episode
from mad_gnn.variants import policy_parts
from mad_gnn.xla import check_cpu_scheduler


def actor_config(config: TrainConfig):
    """The policy config that acts on a system padded to any team size: the run's, with its
    team-sized parts sized by the system's ``max_agents`` (acting never needs the critic, so a
    critic on the concatenated team, which only evaluates its training N, is never called)."""
    return dataclasses.replace(config.policy, num_agents=None)


def fixed_team_size(config: TrainConfig) -> Optional[int]:
    """The one team size the run's actor runs at (a direction on the concatenated team), or ``None``."""
    system = config.network_system
    return policy_parts(config.policy, system.spec(system.with_max_agents(config.env, config.num_agents))).team_size


def check_sizes(config: TrainConfig, sizes: Sequence[int]) -> None:
    team = fixed_team_size(config)
    if team is not None:
        bad = [n for n in sizes if n != team]
        if bad:
            raise ValueError(
                f"the centralized actor concatenates the observations of exactly N={team} "
                f"agents (its training N); it cannot run at N={bad}. Evaluate it at N={team}."
            )
    if any(int(n) < 1 for n in sizes):
        raise ValueError(f"team sizes must be >= 1, got {list(sizes)}")


# message slots (nodes x senders read per node) of the episodes vmapped together: more is slower per
# episode on the 2-core CPU (docs/design_choices.md, "Implementation choices measured for speed")
MESSAGE_SLOTS_PER_BATCH = 160_000
MAX_EPISODES_PER_BATCH = 64


def episodes_per_batch(config: TrainConfig, max_agents: int, system=None) -> int:
    """How many episodes ``evaluate`` vmaps together at ``max_agents``: the largest power of two whose
    graph work, ``E x K`` message slots per episode (``K = E`` on a dense graph, times the agents in
    the ego mode), stays within ``MESSAGE_SLOTS_PER_BATCH``, from 1 to ``MAX_EPISODES_PER_BATCH``.
    The sizes come from the first observation's shapes (``jax.eval_shape``: nothing runs)."""
    system = config.network_system if system is None else system
    env_params = system.with_max_agents(config.env, max_agents)
    n = jax.ShapeDtypeStruct((), jnp.int32)
    obs, _ = jax.eval_shape(lambda k, n: system.reset(k, env_params, n), jax.random.PRNGKey(0), n)
    e = obs.node_mask.shape[-1]
    slots = e * (e if obs.neighbours is None else obs.neighbours.index.shape[-1])
    if config.policy.graph == "ego":
        slots *= obs.agent_mask.shape[-1]
    fit = max(1, MESSAGE_SLOTS_PER_BATCH // slots)
    return int(min(MAX_EPISODES_PER_BATCH, 2 ** (fit.bit_length() - 1)))


CONVERGED = 0.05  # an episode converged where its final error is below this fraction of its initial one
BASE = "base"  # the base controller alone, a reference every system has


def reference_controllers(system) -> dict:
    """Every reference controller of ``system`` by name: ``base`` (the base controller alone, ``u =
    u_base``) and the system's own (``NetworkSystem.reference_controllers``)."""
    base = ReferenceController(
        description="the base controller alone (u = u_base)",
        act=lambda ctrl, state, params: system.base_controller(state, params),
    )
    return {BASE: base, **system.reference_controllers()}


def reference_controller(system, name: str) -> ReferenceController:
    known = reference_controllers(system)
    if name not in known:
        raise ValueError(f"system {system.name!r} has no reference controller {name!r}; it has {sorted(known)}")
    return known[name]


def fit_controller(config: TrainConfig, name: str, seed: int = 0, system=None):
    """What ``name``'s ``fit`` returns on the run's scenario without its faults (``nominal_scenario``)
    at the run's team size, or ``None``."""
    system = config.network_system if system is None else system
    ref = reference_controller(system, name)
    if ref.fit is None:
        return None
    # tuned on the model, as an engineer tunes it: the scenario's faults are unknown to the fit too
    env = system.nominal_scenario(system.with_max_agents(config.env, config.num_agents))
    return ref.fit(jax.random.PRNGKey(seed), env, config.num_agents)


def make_rollout(
    config: TrainConfig,
    max_agents: int,
    deterministic: bool = True,
    record_states: bool = False,
    system=None,
    controller: Optional[str] = None,
):
    """``rollout(params, key, num_agents) -> dict`` of one episode of the system padded to ``max_agents``:
    the team return, the system's episode metrics, the error-state norm after every step, its ratio
    ``error_ratio`` (final over initial), ``converged`` (that ratio below ``CONVERGED``) and
    ``settling_steps``, the steps after which the ratio stays below ``CONVERGED`` (the episode's
    length where it is not below at the end).

    ``controller``: ``None``, the policy acts (``params`` its ``{"actor": ...}``); else the name of a
    reference controller (``reference_controllers``) that acts instead, ``params`` then what its
    ``fit`` returned (``fit_controller``). The key fixes the start and the disturbance whatever
    acts: a policy and a controller given the same key run the same episode."""
    system = config.network_system if system is None else system
    env_params = system.with_max_agents(config.env, max_agents)
    if controller is None:
        policy = make_policy(actor_config(config), system.spec(env_params))
    else:
        ref, policy = reference_controller(system, controller), NO_POLICY

    def kept(state, obs):
        out = {"error_norm": jnp.linalg.norm(system.error_state(state, env_params))}
        overflow = graph_overflow(obs)
        if overflow is not None:
            out["graph_overflow"] = overflow
        return {**out, "state": state} if record_states else out

    def rollout(params, key, num_agents):
        act = None
        if controller is not None:
            ctrl = params
            if ref.setup is not None:  # set up at the state the episode's reset gives (rollout's reset key)
                start = system.reset(jax.random.split(key)[0], env_params, num_agents)[1]
                ctrl = ref.setup(params, start, env_params)

            def act(state):
                return ref.act(ctrl, state, env_params)

        traj, (_, start) = run_episode(
            system, env_params, policy, params, key, num_agents, deterministic=deterministic, extra=kept, controller=act
        )
        e0 = jnp.linalg.norm(system.error_state(start, env_params))
        ratios = traj.extra["error_norm"] / jnp.maximum(e0, jnp.finfo(e0.dtype).tiny)
        ratio = ratios[-1]
        # the steps after which the error stays below CONVERGED of the initial (the episode's length: never)
        steps = jnp.arange(1, ratios.shape[0] + 1)
        settling = jnp.max(jnp.where(ratios >= CONVERGED, steps, 0))
        result = {
            "team_return": traj.team_reward.sum(),
            **system.episode_metrics(traj.info, num_agents),
            "error_norm": traj.extra["error_norm"],
            "error_ratio": ratio,
            "converged": (ratio < CONVERGED).astype(jnp.float32),
            "settling_steps": settling.astype(jnp.float32),
        }
        if "graph_overflow" in traj.extra:  # the largest count of any step's lists
            result["graph_overflow"] = traj.extra["graph_overflow"].max().astype(jnp.float32)
        if record_states:
            result["states"] = traj.extra["state"]
            result["initial_state"] = start
        return result

    return rollout


def evaluate(
    config: TrainConfig,
    params,
    sizes: Sequence[int],
    episodes: int = 100,
    seed: int = 0,
    chunk: Optional[int] = None,
    stacked: bool = False,
    system=None,
    controller: Optional[str] = None,
):
    """Per team size: mean and std of the team return per episode, the return per agent, the share
    of episodes that converged (final error below ``CONVERGED`` of the initial), the mean and worst
    final/initial error ratio, and the mean of each of the system's episode metrics (navigation:
    goal-reach rate, collisions per agent; the grid: the frequency deviation).

    ``params`` holds ``{"actor": ...}`` (a critic, if present, is ignored). With ``stacked=True``
    its leaves have a leading seed axis: all seeds run in the same program (vmapped) and the
    result is a list with one dict per seed; otherwise one dict ``{N: {...}}``. ``controller``
    names a reference controller that acts instead of the policy (``params`` is then unused, and
    the result is that of one "seed": a list of one dict with ``stacked``), on the same episodes:
    the same ``seed`` gives the same starts and disturbances. ``chunk``: the episodes vmapped
    together (``episodes_per_batch`` by default), the rest mapped in sequence.
    """
    check_cpu_scheduler("mad_gnn.evaluate.evaluate")
    sizes = [int(n) for n in sizes]
    if controller is None:
        check_sizes(config, sizes)
    elif any(n < 1 for n in sizes):
        raise ValueError(f"team sizes must be >= 1, got {sizes}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    rollout = make_rollout(config, max(sizes), system=system, controller=controller)
    if chunk is None:
        chunk = episodes_per_batch(config, max(sizes), system=system)
    elif chunk < 1:
        raise ValueError(f"chunk must be >= 1 episodes, got {chunk}")
    n_arr = jnp.repeat(jnp.asarray(sizes, jnp.int32), episodes)
    keys = jax.random.split(jax.random.PRNGKey(seed), len(sizes) * episodes)
    if controller is None:
        actor = {"actor": params["actor"]}
        if not stacked:
            actor = jax.tree.map(lambda x: x[None], actor)
    else:  # one "seed": what the controller's fit returned (a placeholder leaf where it has none)
        fitted = fit_controller(config, controller, seed=seed, system=system)
        actor = jax.tree.map(lambda x: jnp.asarray(x)[None], jnp.zeros(()) if fitted is None else fitted)

    @jax.jit
    def run(actor, keys, n_arr):
        def one_seed(p):
            return jax.lax.map(lambda kn: rollout(p, kn[0], kn[1]), (keys, n_arr), batch_size=min(chunk, len(keys)))

        return jax.vmap(one_seed)(actor)

    out = jax.device_get(run(actor, keys, n_arr))
    per_seed = []
    for s in range(out["team_return"].shape[0]):
        results = {}
        for i, n in enumerate(sizes):
            sl = slice(i * episodes, (i + 1) * episodes)
            ret = np.asarray(out["team_return"][s, sl], np.float64)
            ratio = np.asarray(out["error_ratio"][s, sl], np.float64)
            results[n] = {
                "N": n,
                "episodes": episodes,
                "return_mean": float(ret.mean()),
                "return_std": float(ret.std()),
                "return_per_agent": float(ret.mean() / n),
                "error_ratio_mean": float(np.mean(ratio)),
                "error_ratio_max": float(np.max(ratio)),
                **{
                    k: float(np.mean(v[s, sl]))
                    for k, v in out.items()
                    if k not in ("team_return", "error_norm", "error_ratio")
                },
            }
        per_seed.append(results)
    return per_seed if stacked else per_seed[0]


SPREAD_KEYS = ("N", "episodes", "return_mean", "return_std", "return_per_agent")


def summarize_seeds(per_seed: list[dict], n: int) -> dict:
    """Across training seeds at team size ``n``: the mean of the per-seed mean returns and their std
    (Table 1's spread), the mean episode std, the per-agent return and its spread, the worst error
    ratio of any seed, and the mean over seeds of every other metric (``converged``, the system's
    episode metrics)."""
    r = [ps[n] for ps in per_seed]
    means = np.array([x["return_mean"] for x in r])
    out = {
        "N": n,
        "episodes": r[0]["episodes"],
        "seeds": len(r),
        "return_mean": float(means.mean()),
        "return_std_seeds": float(means.std()),
        "return_std_episodes": float(np.mean([x["return_std"] for x in r])),
        "return_per_agent": float(means.mean() / n),
        "return_per_agent_std_seeds": float(means.std() / n),
    }
    for key in r[0]:
        if key in SPREAD_KEYS or key in out:
            continue
        values = [x[key] for x in r]
        out[key] = float(np.max(values)) if key == "error_ratio_max" else float(np.mean(values))
    out["per_seed_return"] = [float(m) for m in means]
    return out
