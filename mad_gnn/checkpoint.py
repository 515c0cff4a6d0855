"""Run directories and orbax checkpoints of ``RunnerState``.

A run directory holds ``config.json`` (the ``TrainConfig``), ``metrics.jsonl`` (one line per
update and seed), ``checkpoints/<update>/`` (orbax) and ``learning_curve.png``. Orbax writes a
checkpoint into a temporary directory and renames it when complete, so a run killed at any
moment leaves the latest *complete* checkpoint intact; ``latest_step`` only sees complete ones.
"""
from __future__ import annotations

import json
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mad_gnn.config import TrainConfig

# Fields that may differ between a checkpoint's run and the run resuming it: they change how long
# or how the run is driven, never what a state means.
RESUMABLE_FIELDS = {"total_env_steps", "checkpoint_every", "keep_checkpoints"}


class CheckpointError(ValueError):
    pass


def _manager(run_dir: pathlib.Path, keep: int) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    return ocp.CheckpointManager(run_dir.resolve() / "checkpoints", options=options)


def write_config(run_dir: pathlib.Path, config: TrainConfig) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "config.json.tmp"
    tmp.write_text(config.to_json())
    tmp.replace(run_dir / "config.json")  # atomic


# fields that runs saved before they existed had, with the value they had then
LEGACY_VALUES = {"policy.graph": "ego", "policy.critic_time": False, "policy.critic_layer_norm": False,
                 "entropy_bonus": "gaussian", "policy.mag_init_scale": 1.0, "policy.actor_layer_norm": False,
                 "policy.bound_mean": False, "policy.no_stability_action": "gaussian",
                 "env.link_drop_prob": 0.0}
# fields renamed since, old name -> new name (same group, same meaning)
RENAMED_FIELDS = {"env.edge_radius": "env.comm_radius"}


def read_config(run_dir: pathlib.Path) -> TrainConfig:
    path = pathlib.Path(run_dir) / "config.json"
    if not path.exists():
        raise CheckpointError(f"{run_dir} is not a run directory: {path} is missing")
    saved = json.loads(path.read_text())
    for old, new in RENAMED_FIELDS.items():
        group, _, old_field = old.rpartition(".")
        holder = saved.get(group) if group else saved
        if isinstance(holder, dict) and old_field in holder:
            new_field = new.rpartition(".")[2]
            if new_field in holder:
                raise CheckpointError(f"{path} has both {old!r} and its new name {new!r}")
            holder[new_field] = holder.pop(old_field)
    # a field added after a run was saved takes the value that run had, not today's default: e.g.
    # the actor's parameters have the same shapes in both graph modes, so reading an ego-graph run
    # as "scene" would silently change its policy
    for name, value in LEGACY_VALUES.items():
        group, _, field = name.rpartition(".")
        holder = saved.get(group) if group else saved
        if isinstance(holder, dict) and field not in holder:
            holder[field] = value
    return TrainConfig.from_dict(saved)


def check_compatible(saved: TrainConfig, config: TrainConfig) -> None:
    """Raise ``CheckpointError`` naming every field that makes ``saved``'s state unusable by ``config``."""
    a, b = saved.to_flat(), config.to_flat()
    diff = sorted(k for k in a.keys() | b.keys() if k not in RESUMABLE_FIELDS and a.get(k) != b.get(k))
    if diff:
        detail = ", ".join(f"{k}: checkpoint {a.get(k)!r} vs requested {b.get(k)!r}" for k in diff)
        raise CheckpointError(f"checkpoint config is incompatible with the requested config ({detail})")


def latest_step(run_dir: pathlib.Path) -> int | None:
    ckpt = pathlib.Path(run_dir) / "checkpoints"
    if not ckpt.exists():
        return None
    with _manager(pathlib.Path(run_dir), 1 << 30) as mngr:
        return mngr.latest_step()


def save(run_dir: pathlib.Path, step: int, state: Any, keep: int = 3) -> None:
    with _manager(pathlib.Path(run_dir), keep) as mngr:
        mngr.save(step, args=ocp.args.StandardSave(state))
        mngr.wait_until_finished()


def restore(run_dir: pathlib.Path, like: Any, step: int | None = None) -> tuple[int, Any]:
    """Restore the checkpoint at ``step`` (default: latest) into the structure of ``like``."""
    run_dir = pathlib.Path(run_dir)
    with _manager(run_dir, 1 << 30) as mngr:
        step = mngr.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {run_dir / 'checkpoints'}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        try:
            state = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # noqa: BLE001 - orbax raises several types for a mismatched tree
            raise CheckpointError(f"checkpoint {run_dir}/checkpoints/{step} does not match the requested "
                                  f"model/optimizer structure: {e}") from e
    # orbax may return leaves with other shapes if the tree matched by name only; verify
    for got, want in zip(jax.tree.leaves(state), jax.tree.leaves(like)):
        if np.shape(got) != np.shape(want):
            raise CheckpointError(f"checkpoint leaf shape {np.shape(got)} differs from expected {np.shape(want)}")
    return step, state


def read_metrics(run_dir: pathlib.Path) -> list[dict]:
    """A run's metric rows, in the order logged, ``wall_time`` counted across its resumes."""
    path = pathlib.Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    return cumulative_wall_time([json.loads(line) for line in path.read_text().splitlines() if line.strip()])


def cumulative_wall_time(rows: list[dict]) -> list[dict]:
    """``rows`` with ``wall_time`` counted across resumes: the seconds the run's processes spent
    from their start to each update, the time between them left out. Logs written before session
    6 restarted the clock at each resume; a drop in ``wall_time`` marks one, and the time of the
    processes before it is added back (exact, unless a process ran shorter than the next one's
    first segment, which then goes unnoticed)."""
    out, offset, last_raw, last = [], 0.0, None, 0.0
    for r in rows:
        raw = r.get("wall_time")
        if raw is None:
            out.append(r)
            continue
        if last_raw is not None and raw < last_raw:
            offset = last
        last_raw, last = raw, raw + offset
        out.append({**r, "wall_time": last})
    return out


def write_metrics(run_dir: pathlib.Path, rows: list[dict]) -> None:
    """Rewrite the metrics file atomically (used to drop rows past the checkpoint on resume)."""
    path = pathlib.Path(run_dir) / "metrics.jsonl"
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(path)


def append_metrics(run_dir: pathlib.Path, rows: list[dict]) -> None:
    with open(pathlib.Path(run_dir) / "metrics.jsonl", "a") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
