"""Run directories and orbax checkpoints of ``RunnerState``.

A run directory holds ``config.json`` (the ``TrainConfig``), ``metrics.jsonl`` (one line per
update and seed), ``checkpoints/<update>/`` (orbax) and ``learning_curve.png``. Orbax writes a
checkpoint into a temporary directory and renames it when complete, so a run killed at any
moment leaves the latest *complete* checkpoint intact; ``latest_step`` only sees complete ones.

A damaged run directory (a file cut short by a full disk or an interrupted copy, a config
edited by hand) raises ``CheckpointError`` with one line naming the run, the file or checkpoint
and what is wrong; a damaged checkpoint raises its subclass ``DamagedCheckpointError``, which
tells it apart from a checkpoint that is whole but does not fit the model (``verify``). Reading
never writes into the run directory.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import json
import os
import pathlib
import re
import shutil
import time
import types
import typing
from typing import Any, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp
import tensorstore as ts

from mad_gnn.config import TrainConfig
from mad_gnn.policy import PolicyConfig

# Fields that may differ between a checkpoint's run and the run resuming it: they change how long
# or how the run is driven, never what a state means.
RESUMABLE_FIELDS = {"total_env_steps", "checkpoint_every", "keep_checkpoints"}


class CheckpointError(ValueError):
    """A run directory that cannot be used as asked; the message is one line that names the run
    directory, the file or checkpoint, and what is wrong."""


class DamagedCheckpointError(CheckpointError):
    """Checkpoint ``step`` of ``run_dir`` cannot be read whole: one of its files is missing, cut
    short, not valid JSON or otherwise unreadable. ``what`` says which file and how."""

    def __init__(self, run_dir, step: int, what: str):
        self.run_dir, self.step, self.what = pathlib.Path(run_dir), step, what
        super().__init__(f"checkpoint {step} of {run_dir} is damaged: {what}")


def _manager(run_dir: pathlib.Path, keep: int) -> ocp.CheckpointManager:
    """The manager that saves into ``run_dir/checkpoints`` (and deletes all but the ``keep`` latest).
    Reading goes without one: it creates, deletes and cleans up nothing."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    return ocp.CheckpointManager(run_dir.resolve() / "checkpoints", options=options)


def write_config(run_dir: pathlib.Path, config: TrainConfig) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    tmp = run_dir / "config.json.tmp"
    tmp.write_text(config.to_json())
    tmp.replace(run_dir / "config.json")  # atomic


# fields that runs saved before they existed had, with the value they had then (filled in only
# where this version has the field)
LEGACY_VALUES = {
    "policy.graph": "ego",
    "policy.critic_time": False,
    "policy.critic_layer_norm": False,
    "entropy_bonus": "gaussian",
    "policy.mag_init_scale": 1.0,
    "policy.actor_layer_norm": False,
    "policy.bound_mean": False,
    "policy.no_stability_action": "gaussian",
    "env.link_drop_prob": 0.0,
    "env.link_drop_symmetric": True,
    "system": "navigation",
    "policy.washout": 0.0,
    "policy.magnitude_gain": 0.0,
    "env.power_step": 0.0,
    "env.generator_trip": False,
    "env.step_window": (1, 10),
    "env.breaker_telemetry": False,
    "env.wind_force": 0.0,
    "env.wind_fraction": 1.0,
    "env.wind_start": 0,
    "env.base_integral_gain": 0.0,
    "env.base_consensus_gain": 8.0,
    "env.neighbour_capacity": 0,
    "env.neighbour_row_capacity": 32,
    "env.goal_spread": 0.0,
}
# fields renamed since, old name -> new name (same group, same meaning)
RENAMED_FIELDS = {"env.edge_radius": "env.comm_radius", "env.neighbour_cell_capacity": "env.neighbour_row_capacity"}


def _json_error(e: json.JSONDecodeError) -> str:
    return f"{e.msg}: line {e.lineno} column {e.colno}"


def _fits(value, tp) -> bool:
    """Whether a JSON value can be a field of type hint ``tp`` (a hint JSON cannot express fits)."""
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        return any(_fits(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if origin in (tuple, list, collections.abc.Sequence):
        items = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return isinstance(value, (list, tuple)) and all(_fits(v, items[0]) for v in value) if items else True
    return True


def _describe(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        return " or ".join(_describe(a) for a in typing.get_args(tp))
    if origin in (tuple, list, collections.abc.Sequence):
        items = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return f"a list of {_describe(items[0]).split(' ', 1)[-1]}s" if items else "a list"
    return {type(None): "null", bool: "true or false", int: "an int", float: "a number", str: "a string"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _hints_of(cls, prefix: str) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {prefix + f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _field_hints(saved: dict) -> dict[str, Any]:
    """Flat field name -> type hint of every field this version has; the ``env.`` ones are those
    of the run's system's parameters (left out where that cannot be told: the full read says why)."""
    hints = {k: v for k, v in _hints_of(TrainConfig, "").items() if k not in ("env", "policy")}
    hints.update(_hints_of(PolicyConfig, "policy."))
    try:
        env_cls = type(TrainConfig.from_dict({k: saved[k] for k in ("system",) if k in saved}).env)
        hints.update(_hints_of(env_cls, "env."))
    except (TypeError, ValueError):
        pass
    return hints


def _unknown_fields(e: Exception) -> list[str]:
    """The flat names of the fields that reading a config refused as unknown, if that is what ``e`` says."""
    m = re.fullmatch(r"TrainConfig: unknown field\(s\) \[(.*)\]", str(e))
    if m:
        return re.findall(r"'([^']*)'", m.group(1))
    m = re.search(r"(\w+)\.__init__\(\) got an unexpected keyword argument '(\w+)'", str(e))
    if m is None:
        return []
    group = {"TrainConfig": "", "PolicyConfig": "policy"}.get(m.group(1), "env")
    return [f"{group}.{m.group(2)}" if group else m.group(2)]


def read_config(run_dir: pathlib.Path, complete: bool = False) -> TrainConfig:
    """The ``TrainConfig`` of a run directory. Raises ``CheckpointError`` naming ``config.json`` and
    the field when the file is missing, not valid JSON, holds a field of the wrong type or one
    this version does not know. ``complete``: every field must be there too (fields added since a
    run was saved take the value they had then, ``LEGACY_VALUES``); a missing one otherwise takes
    its default. Loading a model asks for ``complete``: a default in place of a saved value would
    change the policy silently."""
    path = pathlib.Path(run_dir) / "config.json"
    if not path.exists():
        raise CheckpointError(f"{run_dir} is not a run directory: {path} is missing")
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON ({_json_error(e)})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} cannot be read ({e})") from None
    if not isinstance(saved, dict):
        raise CheckpointError(f"{path} holds a JSON {type(saved).__name__}, not an object of config fields")
    for group in ("env", "policy"):
        if not isinstance(saved.get(group, {}), dict):
            raise CheckpointError(
                f"{path}: field {group!r} must be an object of fields, got {json.dumps(saved[group])[:60]}"
            )
    for old, new in RENAMED_FIELDS.items():
        group, _, old_field = old.rpartition(".")
        holder = saved.get(group) if group else saved
        if isinstance(holder, dict) and old_field in holder:
            new_field = new.rpartition(".")[2]
            if new_field in holder:
                raise CheckpointError(f"{path} has both {old!r} and its new name {new!r}")
            holder[new_field] = holder.pop(old_field)
    hints = _field_hints(saved)
    # a field added after a run was saved takes the value that run had, not the current default: e.g.
    # the actor's parameters have the same shapes in both graph modes, so reading an ego-graph run
    # as "scene" would silently change its policy
    for name, value in LEGACY_VALUES.items():
        group, _, field = name.rpartition(".")
        holder = saved.setdefault(group, {}) if group else saved
        if field not in holder and name in hints:
            holder[field] = value
    missing = []
    for name, tp in hints.items():
        group, _, field = name.rpartition(".")
        holder = saved.get(group, {}) if group else saved
        if field not in holder:
            missing.append(name)
        elif not _fits(holder[field], tp):
            raise CheckpointError(
                f"{path}: field {name!r} must be {_describe(tp)}, got {json.dumps(holder[field])[:60]}"
            )
    missing = [m for m in missing if m != "policy.variant"]  # the run's variant is the policy's
    if complete and missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise CheckpointError(f"{path} has no field {', '.join(map(repr, missing[:5]))}{more}")
    try:
        return TrainConfig.from_dict(saved)
    except (TypeError, ValueError) as e:
        unknown = _unknown_fields(e)
        detail = (
            str(e)
            if not unknown
            else f"field {', '.join(map(repr, unknown))} is unknown to this version of "
            "mad_gnn (a config written by a newer or another version?)"
        )
        raise CheckpointError(f"{path}: {detail}") from None


def check_compatible(saved: TrainConfig, config: TrainConfig) -> None:
    """Raise ``CheckpointError`` naming every field that makes ``saved``'s state unusable by ``config``."""
    a, b = saved.to_flat(), config.to_flat()
    diff = sorted(k for k in a.keys() | b.keys() if k not in RESUMABLE_FIELDS and a.get(k) != b.get(k))
    if diff:
        detail = ", ".join(f"{k}: checkpoint {a.get(k)!r} vs requested {b.get(k)!r}" for k in diff)
        raise CheckpointError(f"checkpoint config is incompatible with the requested config ({detail})")


def all_steps(run_dir: pathlib.Path) -> list[int]:
    """The updates of a run's complete checkpoints (orbax's finished ones), oldest first."""
    return sorted(ocp.step.checkpoint_steps(pathlib.Path(run_dir).resolve() / "checkpoints"))


def latest_step(run_dir: pathlib.Path) -> int | None:
    steps = all_steps(run_dir)
    return steps[-1] if steps else None


def save(run_dir: pathlib.Path, step: int, state: Any, keep: int = 3) -> None:
    """Write checkpoint ``step`` of ``state`` and return once it is complete."""
    Saver(run_dir, keep, background=False).save(step, state)


class Saver:
    """A run's checkpoints. With ``background=True`` (one orbax manager for the run) a save returns
    once ``state`` is copied to the host, and the write (mostly orbax's own work) goes on while
    the next segment trains (their times: docs/performance.md, "Host work of a run"); a save waits
    for the write before it, and ``wait()`` or leaving the ``with`` block waits for every write,
    also on an exception, so a run never stops with a write under way. With ``background=False`` each save
    is whole when it returns and leaves no manager open (a multi-process run: a peer that dies
    fails the save that waits for it, and nothing is left to wait on afterwards). A process killed
    mid-write keeps the checkpoint before as its latest complete one: orbax renames a checkpoint
    into place only once it is whole."""

    def __init__(self, run_dir: pathlib.Path, keep: int = 3, background: bool = True):
        self.run_dir, self.keep = pathlib.Path(run_dir), keep
        self._mngr = _manager(self.run_dir, keep) if background else None

    def save(self, step: int, state: Any) -> None:
        if self._mngr is None:
            with _manager(self.run_dir, self.keep) as mngr:
                mngr.save(step, args=ocp.args.StandardSave(state))
                mngr.wait_until_finished()
            return
        self._mngr.wait_until_finished()  # one write at a time; an earlier write's error surfaces here
        self._mngr.save(step, args=ocp.args.StandardSave(state))

    def wait(self) -> None:
        if self._mngr is not None:
            self._mngr.wait_until_finished()

    def __enter__(self) -> "Saver":
        return self

    def __exit__(self, *exc) -> None:
        if self._mngr is not None:
            try:
                self._mngr.wait_until_finished()
            finally:
                self._mngr.close()


def set_aside(run_dir: pathlib.Path, steps: list[int], resumed: int) -> pathlib.Path:
    """Move checkpoints ``steps`` of ``run_dir`` (those past update ``resumed``, which a resume
    from it replaces) into ``run_dir/superseded/resume_from_<resumed>_<UTC time>/checkpoints/``,
    with a copy of metrics.jsonl as it was; nothing is deleted. Returns that directory."""
    run_dir = pathlib.Path(run_dir)
    aside = run_dir / "superseded" / f"resume_from_{resumed}_{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}"
    (aside / "checkpoints").mkdir(parents=True, exist_ok=False)
    if (run_dir / "metrics.jsonl").exists():
        shutil.copy2(run_dir / "metrics.jsonl", aside / "metrics.jsonl")
    for step in steps:
        os.rename(run_dir / "checkpoints" / str(step), aside / "checkpoints" / str(step))
    return aside


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text if len(text) <= 300 else text[:297] + "..."


def _rel(run_dir: pathlib.Path, path: pathlib.Path) -> str:
    """``path`` inside ``run_dir`` as the messages name it: relative to the run directory."""
    try:
        return path.relative_to(run_dir).as_posix()
    except ValueError:
        return str(path)


def _read_json(run_dir: pathlib.Path, path: pathlib.Path, damaged, required: bool = True):
    if not path.exists():
        if required:
            raise damaged(f"{_rel(run_dir, path)} is missing")
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise damaged(f"{_rel(run_dir, path)} is not valid JSON ({_json_error(e)})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise damaged(f"{_rel(run_dir, path)} cannot be read ({_one_line(e)})") from None


def _ocdbt_file(item: pathlib.Path, location: str) -> tuple[pathlib.Path, int]:
    """The file an OCDBT location (``value:<dir>:<file>:<offset>:<length>``, ``btreenode:...``)
    refers to and the byte its reference ends at."""
    head, offset, length = location.rsplit(":", 2)
    _, base, rel = head.split(":", 2)
    return item / base / rel, int(offset) + int(length)


def _check_ocdbt(run_dir: pathlib.Path, step: int, item: pathlib.Path, context) -> None:
    """Walk the OCDBT database of a checkpoint item: every B-tree node and every data file its
    values are in must be there, at least as long as the references into it reach."""

    def damaged(what):
        return DamagedCheckpointError(run_dir, step, what)

    def rel(path):
        return _rel(run_dir, path)

    manifest = item / "manifest.ocdbt"
    if not manifest.is_file():
        raise damaged(f"{rel(manifest)} is missing")
    try:
        base = ts.KvStore.open({"driver": "file", "path": str(item.resolve()) + "/"}, context=context).result()
        versions = ts.ocdbt.dump(base, context=context).result()["versions"]
    except Exception as e:  # noqa: BLE001 - tensorstore raises ValueError/OSError-like status errors
        raise damaged(f"{rel(manifest)} cannot be read ({_one_line(e)})") from None
    ends: dict[pathlib.Path, int] = {}

    def check(path: pathlib.Path, end: int):
        if not path.is_file():
            raise damaged(f"data file {rel(path)} is missing")
        size = path.stat().st_size
        if size < end:
            raise damaged(
                f"data file {rel(path)} is truncated: {size} bytes, where the checkpoint reads up to byte {end}"
            )

    todo = [versions[-1]["root"]["location"]] if versions and "location" in versions[-1]["root"] else []
    while todo:
        node = todo.pop()
        path, end = _ocdbt_file(item, node)
        check(path, end)
        try:
            entries = ts.ocdbt.dump(base, node, context=context).result()["entries"]
        except Exception as e:  # noqa: BLE001
            raise damaged(f"data file {rel(path)} cannot be read ({_one_line(e)})") from None
        for entry in entries:
            for value in entry.values():
                if isinstance(value, str) and value.startswith("value:"):
                    path, end = _ocdbt_file(item, value)
                    ends[path] = max(end, ends.get(path, 0))
                elif isinstance(value, str) and value.startswith("btreenode:"):
                    todo.append(value)
    for path, end in sorted(ends.items()):
        check(path, end)


def _path_name(keys: tuple) -> str:
    return "/".join(map(str, keys))


def verify(run_dir: pathlib.Path, step: int, like: Any) -> None:
    """Check that checkpoint ``step`` of ``run_dir`` is whole and holds a state of the structure of
    ``like`` (arrays or ``jax.ShapeDtypeStruct``), reading every file of it synchronously (no
    asyncio, so a failure leaves no read in flight for orbax's closed event loop to trip on).

    Raises ``DamagedCheckpointError`` for a file that is missing, truncated, not valid JSON or
    unreadable; ``CheckpointError`` for a checkpoint written by an orbax version this one cannot
    read, or one whose arrays differ from ``like``'s (the first differing parameter path named)."""
    run_dir = pathlib.Path(run_dir)
    step_dir, item = run_dir / "checkpoints" / str(step), run_dir / "checkpoints" / str(step) / "default"

    def damaged(what):
        return DamagedCheckpointError(run_dir, step, what)

    def rel(path):
        return _rel(run_dir, path)

    if not step_dir.is_dir():
        steps = all_steps(run_dir)
        raise CheckpointError(
            f"{run_dir} has no complete checkpoint {step} (complete: {', '.join(map(str, steps)) if steps else 'none'})"
        )
    _read_json(run_dir, step_dir / "_CHECKPOINT_METADATA", damaged, required=False)
    if not item.is_dir():
        raise damaged(f"{rel(item)} is missing")
    meta = _read_json(run_dir, item / "_METADATA", damaged)
    tree = meta.get("tree_metadata") if isinstance(meta, dict) else None
    if not isinstance(tree, dict):
        raise CheckpointError(
            f"checkpoint {step} of {run_dir} was written by an incompatible version of orbax: "
            f"{rel(item / '_METADATA')} has no tree_metadata, which orbax {ocp.__version__} reads"
        )
    if not meta.get("use_ocdbt"):
        raise CheckpointError(
            f"checkpoint {step} of {run_dir} was written by an incompatible version of orbax: "
            f"{rel(item / '_METADATA')} says it is not in the OCDBT format, the only one mad_gnn reads"
        )
    saved = {}
    try:
        for entry in tree.values():
            saved[tuple(str(k["key"]) for k in entry["key_metadata"])] = entry["value_metadata"]["value_type"] != "None"
    except (KeyError, TypeError, AttributeError):
        raise damaged(f"{rel(item / '_METADATA')} has a malformed tree_metadata entry") from None
    want = ocp.tree.to_flat_dict(like, keep_empty_nodes=True)
    arrays = {k: v for k, v in want.items() if hasattr(v, "shape")}

    def mismatch(diffs: list[str]):
        more = f" (and {len(diffs) - 1} more differences)" if len(diffs) > 1 else ""
        return CheckpointError(
            f"checkpoint {step} of {run_dir} does not match the model its config describes: "
            f"{diffs[0]}{more}; the config changed since the checkpoint was written, or another "
            "version of mad_gnn wrote it"
        )

    diffs = (
        [
            f"parameter {_path_name(k)} is in the checkpoint but not in the model"
            for k in sorted(saved.keys() - want.keys())
        ]
        + [
            f"parameter {_path_name(k)} is in the model but not in the checkpoint"
            for k in sorted(want.keys() - saved.keys())
        ]
        + [
            f"parameter {_path_name(k)} is {'an array' if saved[k] else 'empty'} in the checkpoint and "
            f"{'an array' if k in arrays else 'empty'} in the model"
            for k in sorted(saved.keys() & want.keys())
            if saved[k] != (k in arrays)
        ]
    )
    if diffs:
        raise mismatch(diffs)
    context = ts.Context()
    _check_ocdbt(run_dir, step, item, context)
    kvstore = {"driver": "ocdbt", "base": f"file://{item.resolve()}/"}
    driver = "zarr3" if meta.get("use_zarr3") else "zarr"
    opening = {
        k: ts.open(
            {"driver": driver, "kvstore": {**kvstore, "path": ".".join(k) + "/"}}, open=True, read=True, context=context
        )
        for k in arrays
    }
    opened = {}
    for k, future in opening.items():
        try:
            opened[k] = future.result()
        except Exception as e:  # noqa: BLE001
            raise damaged(f"the array of parameter {_path_name(k)} cannot be opened ({_one_line(e)})") from None
    diffs = [
        f"parameter {_path_name(k)} has shape {tuple(a.shape)} and dtype {a.dtype.numpy_dtype} in the checkpoint, "
        f"{tuple(arrays[k].shape)} and {np.dtype(arrays[k].dtype)} in the model"
        for k, a in opened.items()
        if tuple(a.shape) != tuple(arrays[k].shape) or a.dtype.numpy_dtype != np.dtype(arrays[k].dtype)
    ]
    if diffs:
        raise mismatch(diffs)
    reading = {k: a.read() for k, a in opened.items()}
    for k, future in reading.items():
        try:
            future.result()
        except Exception as e:  # noqa: BLE001
            raise damaged(f"the array of parameter {_path_name(k)} cannot be read ({_one_line(e)})") from None


def newest_complete(run_dir: pathlib.Path, like: Any, before: Optional[int] = None) -> Optional[int]:
    """The latest checkpoint of ``run_dir`` (before update ``before``) that ``verify`` accepts, or None."""
    for step in reversed(all_steps(run_dir)):
        if before is not None and step >= before:
            continue
        try:
            verify(run_dir, step, like)
        except CheckpointError:
            continue
        return step
    return None


def restore(run_dir: pathlib.Path, like: Any, step: int | None = None, check: bool = True) -> tuple[int, Any]:
    """Restore the checkpoint at ``step`` (default: latest) into the structure of ``like``, having
    ``verify``'d it (``check``; skip only what was verified just before)."""
    run_dir = pathlib.Path(run_dir)
    if step is None:
        step = latest_step(run_dir)
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {run_dir / 'checkpoints'}")
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    if check:
        verify(run_dir, step, abstract)
    with ocp.Checkpointer(ocp.StandardCheckpointHandler()) as checkpointer:
        try:
            state = checkpointer.restore(
                run_dir.resolve() / "checkpoints" / str(step) / "default", args=ocp.args.StandardRestore(abstract)
            )
        except Exception as e:  # noqa: BLE001 - orbax raises several types
            raise CheckpointError(f"checkpoint {step} of {run_dir} could not be restored: {_one_line(e)}") from e
    # orbax may return leaves with other shapes if the tree matched by name only; verify
    for got, want in zip(jax.tree.leaves(state), jax.tree.leaves(like)):
        if np.shape(got) != np.shape(want):
            raise CheckpointError(
                f"checkpoint {step} of {run_dir}: leaf shape {np.shape(got)} differs from expected {np.shape(want)}"
            )
    return step, state


def read_metrics(run_dir: pathlib.Path, fields: tuple[str, ...] = ()) -> list[dict]:
    """A run's metric rows, in the order logged, ``wall_time`` counted across its resumes. Each of
    ``fields`` must be an int in every row. A last line cut short (a process killed while
    appending it; its update was never checkpointed) is left out; a line that is not valid JSON
    anywhere else raises ``CheckpointError`` naming the file and the line."""
    path = pathlib.Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        return []
    try:
        lines = path.read_text().split("\n")
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path} cannot be read ({e})") from None
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            if number == len(lines):  # no newline after it: the append was cut short
                break
            raise CheckpointError(f"{path} line {number} is not valid JSON ({e.msg}: column {e.colno})") from None
        if not isinstance(row, dict):
            raise CheckpointError(f"{path} line {number} holds a JSON {type(row).__name__}, not an object of metrics")
        for name in fields:
            if name not in row:
                raise CheckpointError(f"{path} line {number} has no field {name!r}")
            if not isinstance(row[name], int) or isinstance(row[name], bool):
                raise CheckpointError(
                    f"{path} line {number}: field {name!r} must be an int, got {json.dumps(row[name])[:60]}"
                )
        wall = row.get("wall_time")
        if wall is not None and (not isinstance(wall, (int, float)) or isinstance(wall, bool)):
            raise CheckpointError(
                f"{path} line {number}: field 'wall_time' must be a number, got {json.dumps(wall)[:60]}"
            )
        rows.append(row)
    return cumulative_wall_time(rows)


def cumulative_wall_time(rows: list[dict]) -> list[dict]:
    """``rows`` with ``wall_time`` counted across resumes: the seconds the run's processes spent
    from their start to each update, the time between them left out. Older logs restarted the
    clock at each resume; a drop in ``wall_time`` marks one, and the time of the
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
