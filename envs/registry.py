"""Systems by name, for configs and command lines (``TrainConfig.system``, ``--system``).

Built-in systems are imported only when asked for. ``register("ring", RingOscillators)`` adds a
user's own (a class or any zero-argument factory returning a ``NetworkSystem``).
"""
from __future__ import annotations

import importlib
from typing import Callable

from envs.system import NetworkSystem, check_system

_BUILTIN = {"navigation": "envs.navigation:Navigation", "power_grid": "envs.power_grid:PowerGrid"}
_REGISTERED: dict[str, Callable[[], NetworkSystem]] = {}
_INSTANCES: dict[str, NetworkSystem] = {}


def register(name: str, factory: Callable[[], NetworkSystem]) -> None:
    if not isinstance(name, str) or not name:
        raise ValueError(f"a system's name must be a non-empty string, got {name!r}")
    _REGISTERED[name] = factory
    _INSTANCES.pop(name, None)


def names() -> list[str]:
    return sorted(set(_BUILTIN) | set(_REGISTERED))


def get(name: str) -> NetworkSystem:
    """The system registered as ``name`` (one instance per name)."""
    if name in _INSTANCES:
        return _INSTANCES[name]
    if name in _REGISTERED:
        system = _REGISTERED[name]()
    elif name in _BUILTIN:
        module, attr = _BUILTIN[name].split(":")
        system = getattr(importlib.import_module(module), attr)()
    else:
        raise ValueError(f"unknown system {name!r}; known: {names()} (envs.registry.register adds one)")
    check_system(system)
    _INSTANCES[name] = system
    return system
