"""Systems by name, for configs and command lines (``TrainConfig.system``, ``--system``).

A system is named in one of four ways, tried in this order:

* a name given to ``register("ring", Ring)`` in this process (a class, or any zero-argument factory
  returning a ``NetworkSystem``);
* a built-in name: ``navigation``, ``power_grid`` (imported only when asked for);
* ``module:ATTR``, an importable module and the class (or factory, or instance) in it, as
  ``uvicorn module:app`` names an app, e.g. ``my_package.platoon:Platoon``;
  ``path/to/file.py:ATTR`` loads a file that is not on the path;
* the name of an entry point of the group ``mad_gnn.systems`` of an installed package, whose value
  is a ``module:ATTR``: ``[project.entry-points."mad_gnn.systems"] platoon = "my_package.platoon:Platoon"``.

A run records the name it was trained with (``config.json``'s ``system``), so every command loads
the same system again; a ``path/to/file.py:ATTR`` is recorded with the file's absolute path.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.metadata
import importlib.util
import pathlib
import sys
from typing import Callable

from envs.system import NetworkSystem, check_system

ENTRY_POINT_GROUP = "mad_gnn.systems"
_BUILTIN = {"navigation": "envs.navigation:Navigation", "power_grid": "envs.power_grid:PowerGrid"}
_REGISTERED: dict[str, Callable[[], NetworkSystem]] = {}
_INSTANCES: dict[str, NetworkSystem] = {}


def register(name: str, factory: Callable[[], NetworkSystem]) -> None:
    if not isinstance(name, str) or not name:
        raise ValueError(f"a system's name must be a non-empty string, got {name!r}")
    if ":" in name:
        raise ValueError(f"a registered system's name has no ':' (that names module:ATTR), got {name!r}")
    _REGISTERED[name] = factory
    _INSTANCES.pop(name, None)


def _entry_points() -> dict[str, str]:
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def names() -> list[str]:
    """Every system known by a plain name: built in, registered, or an installed entry point."""
    return sorted(set(_BUILTIN) | set(_REGISTERED) | set(_entry_points()))


def is_file_reference(name: str) -> bool:
    module, sep, _ = name.rpartition(":")
    return bool(sep) and module.endswith(".py")


def canonical(name: str) -> str:
    """The name a run records: ``path/to/file.py:ATTR`` with the file's absolute path, else as given."""
    if isinstance(name, str) and is_file_reference(name):
        path, _, attr = name.rpartition(":")
        return f"{pathlib.Path(path).expanduser().resolve()}:{attr}"
    return name


def _import_file(path: str):
    file = pathlib.Path(path).expanduser().resolve()
    if not file.is_file():
        raise ValueError(f"system file {str(file)!r} does not exist")
    # one module per file, under a name no import can clash with; kept in sys.modules, where
    # dataclasses and type hints look their module up
    module_name = f"mad_gnn_system_{file.stem}_{hashlib.sha1(str(file).encode()).hexdigest()[:10]}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[module_name]
        raise
    return module


def _load_reference(reference: str, label: str) -> NetworkSystem:
    """The system ``module:ATTR`` or ``file.py:ATTR`` names; ``label`` is how errors name it."""
    module_name, sep, attr = reference.rpartition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"system {label!r}: expected module:ATTR or path/to/file.py:ATTR")
    try:
        module = _import_file(module_name) if module_name.endswith(".py") else importlib.import_module(module_name)
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001 - any failure of the user's module is reported as one line
        what = "file" if module_name.endswith(".py") else "module"
        raise ValueError(f"system {label!r}: cannot import {what} {module_name!r}: {type(e).__name__}: {e}") from e
    target = module
    for part in attr.split("."):
        if not hasattr(target, part):
            raise ValueError(f"system {label!r}: {module_name!r} has no attribute {attr!r}")
        target = getattr(target, part)
    system = target if isinstance(target, NetworkSystem) else target() if callable(target) else target
    return system


def get(name: str) -> NetworkSystem:
    """The system ``name`` names (one instance per name); ``ValueError`` naming what is wrong."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a system's name must be a non-empty string, got {name!r}")
    name = canonical(name)
    if name in _INSTANCES:
        return _INSTANCES[name]
    if name in _REGISTERED:
        system = _REGISTERED[name]()
    elif name in _BUILTIN:
        module, attr = _BUILTIN[name].split(":")
        system = getattr(importlib.import_module(module), attr)()
    elif ":" in name:
        system = _load_reference(name, name)
    else:
        points = _entry_points()
        if name not in points:
            raise ValueError(
                f"unknown system {name!r}; known: {names()}, or name one as module:CLASS or "
                f"path/to/file.py:CLASS (entry points of the group {ENTRY_POINT_GROUP!r} add names)"
            )
        system = _load_reference(points[name], name)
    check_system(system)  # TypeError naming what the object lacks
    _INSTANCES[name] = system
    return system
