"""Command-line overrides of ``TrainConfig``: every field is a ``--flag`` (nested ones dotted)."""

from __future__ import annotations

import argparse
import typing

from envs import registry
from mad_gnn.config import TrainConfig, field_types


def _parser_for(tp):
    """A string -> value converter for a config field's type hint."""
    origin = typing.get_origin(tp)
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if origin is typing.Union and len(args) == 1:  # Optional[X]
        inner = _parser_for(args[0])
        return lambda s: None if s.lower() in ("none", "null") else inner(s)
    if tp is bool:

        def parse_bool(s):
            if s.lower() in ("1", "true", "yes", "on"):
                return True
            if s.lower() in ("0", "false", "no", "off"):
                return False
            raise argparse.ArgumentTypeError(f"expected true/false, got {s!r}")

        return parse_bool
    if origin in (tuple, typing.Sequence) or tp in (tuple,) or str(origin) == "<class 'collections.abc.Sequence'>":
        return lambda s: tuple(int(x) for x in s.split(",") if x)
    if tp in (int, float, str):
        return tp
    return str


def add_config_flags(parser: argparse.ArgumentParser, systems=()) -> None:
    """A ``--flag`` for every field of ``TrainConfig``; the ``--env.*`` flags of every system known
    by name (``envs.registry.names``) and of ``systems`` (e.g. the ``module:CLASS`` of a command
    line's ``--system``, or a run's recorded system, whose loading errors are raised); a flag that
    is not a field of the chosen system's parameters is refused by name when the config is built.
    A flag the parser already has (a command's own ``--seed``) is left to the command."""
    group = parser.add_argument_group(
        "config fields (see mad_gnn/config.py, mad_gnn/policy.py and the system's parameters in envs/)"
    )
    defaults = TrainConfig().to_flat()
    seen = {
        name: (tp, [repr(defaults[name])])
        for name, tp in field_types("navigation").items()
        if not name.startswith("env.")
    }
    asked = [s for s in systems if s]
    for system in [*registry.names(), *asked]:
        try:
            env_types = {k: v for k, v in field_types(system).items() if k.startswith("env.")}
            env = registry.get(system).default_params()
        except (ImportError, ValueError, TypeError):  # a known system that cannot be built here
            if system in asked:
                raise
            continue
        label = registry.get(system).name or system
        for name, tp in env_types.items():
            value = f"{label} {getattr(env, name[4:])!r}"
            if name in seen:
                if value not in seen[name][1]:
                    seen[name][1].append(value)
                continue
            seen[name] = (tp, [value])
    taken = set(parser._option_string_actions)  # a command's own flag (e.g. its --seed) keeps its meaning
    for name, (tp, values) in seen.items():
        flag = "--" + name.replace("_", "-")
        if flag in taken:
            continue
        group.add_argument(
            flag,
            dest="cfg:" + name,
            type=_parser_for(tp),
            default=None,
            metavar=type_name(tp),
            help="default " + ", ".join(values),
        )


def system_arg(argv) -> str | None:
    """The value of ``--system`` in a command line, read before its parser is built (the flags of a
    ``module:CLASS`` system are known only once it is loaded)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--system", default=None)
    return pre.parse_known_args(argv)[0].system


def type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def config_overrides(args: argparse.Namespace) -> dict:
    """The config fields given on the command line, flat (``{"policy.kp": 2.0, ...}``)."""
    return {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg:") and v is not None}


def config_from_args(args: argparse.Namespace, base: TrainConfig | None = None) -> TrainConfig:
    """The base config (default ``TrainConfig()``) with every flag given on the command line applied."""
    base = TrainConfig() if base is None else base
    overrides = config_overrides(args)
    return base.replace(**overrides) if overrides else base
