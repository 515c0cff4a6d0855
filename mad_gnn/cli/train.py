"""Train a policy: ``mad-gnn train --n 5 --seeds 3 [--variant no_stability] [--lr 3e-4 ...]``.

``--system`` names the network system: ``navigation`` (default), ``power_grid``, an installed
package's entry point of the group ``mad_gnn.systems``, or a system of your own as
``module:CLASS`` (an importable module) or ``path/to/file.py:CLASS``; its ``--env.*`` flags are
its parameters' fields. The run directory records the system, so ``evaluate``, ``gif``,
``extract-seed``, ``copy-run`` and ``--resume`` load it again.

Writes ``runs/<name>/``: config.json, metrics.jsonl, checkpoints/, learning_curve.png (and
tensorboard/ if tensorboardX is installed). ``--resume`` continues a killed run from its last
checkpoint. Every field of ``TrainConfig`` (and of its ``env.`` and ``policy.`` parts) is a flag.

A damaged run directory is refused with one line (exit 2) that names the file or checkpoint and
what is wrong, and nothing in it changes. When the latest checkpoint is damaged (a file of it cut
short or missing), that line names the newest complete one; ``--resume-from STEP`` continues from
it (or from any complete checkpoint), after moving the checkpoints past STEP, with a copy of
metrics.jsonl, into ``runs/<name>/superseded/`` (nothing is deleted). docs/runs.md, "Damaged run
directories".

``--distributed`` (implied by ``JAX_COORDINATOR_ADDRESS``) runs one process of a multi-process
run: the same command on every host, with the coordinator's address, the process count and
this process's id from the flags, from ``JAX_COORDINATOR_ADDRESS``/``JAX_NUM_PROCESSES``/
``JAX_PROCESS_ID``, or from the cluster (SLURM, Open MPI: JAX detects them). README, "Launching
on a cluster".
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time
import traceback

import jax

from mad_gnn import distributed as dist
from mad_gnn.checkpoint import CheckpointError, read_config
from mad_gnn.cli import prepare
from mad_gnn.cli.flags import add_config_flags, config_from_args, system_arg
from mad_gnn.config import TrainConfig
from mad_gnn.run import NonFiniteError, train_run


def build_config(args) -> TrainConfig:
    flat = {}
    system = getattr(args, "cfg:system")
    if system is not None:  # first: a system's parameters start from its own defaults
        flat["system"] = system
    if args.n is not None:
        flat["num_agents"] = args.n
        if getattr(args, "cfg:env.max_agents") is None:
            flat["env.max_agents"] = args.n
    if args.seeds is not None:
        flat["num_seeds"] = args.seeds
    base = TrainConfig().replace(**flat) if flat else TrainConfig()
    return config_from_args(args, base)


def run_name(config: TrainConfig) -> str:
    """``<system prefix><variant>_n<N>_s<seeds>``; the prefix is the system's (``NetworkSystem.run_prefix``)."""
    return f"{config.network_system.run_prefix()}{config.variant}_n{config.num_agents}_s{config.num_seeds}"


def recorded_system(argv) -> str | None:
    """The system of the run a ``--resume`` command line continues, if its config.json is there."""
    pre = argparse.ArgumentParser(add_help=False)
    for flag in ("--name", "--runs-dir", "--resume-from"):
        pre.add_argument(flag, default=None)
    pre.add_argument("--resume", action="store_true")
    known = pre.parse_known_args(argv)[0]
    if not (known.resume or known.resume_from) or not known.name:
        return None
    try:
        return json.loads((pathlib.Path(known.runs_dir or "runs") / known.name / "config.json").read_text())["system"]
    except (OSError, ValueError, KeyError, TypeError):
        return None  # no run yet, or a damaged one: the resume itself reports it


def main(argv=None):
    prepare()
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=None, help="team size to train on (sets num_agents and env.max_agents)")
    ap.add_argument("--seeds", type=int, default=None, help="number of seeds, vmapped in one program")
    ap.add_argument("--name", default=None, help="run name (default <variant>_n<N>_s<seeds>)")
    ap.add_argument("--runs-dir", default="runs")
    ap.add_argument("--resume", action="store_true", help="continue runs/<name> from its last checkpoint")
    ap.add_argument(
        "--resume-from",
        type=int,
        default=None,
        metavar="STEP",
        help="continue runs/<name> from its checkpoint of update STEP instead of the last (implies "
        "--resume), e.g. the newest complete one when the last is damaged; the checkpoints "
        "past STEP are moved, with a copy of metrics.jsonl, into runs/<name>/superseded/",
    )
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--on-nonfinite",
        choices=["stop", "continue"],
        default="stop",
        help="when a seed's loss or parameters become NaN/inf: stop before checkpointing that state "
        "(default; the last checkpoint stays the last finite one), or warn and continue",
    )
    group = ap.add_argument_group('multi-process runs (README, "Launching on a cluster")')
    group.add_argument(
        "--distributed",
        action="store_true",
        help="join a multi-process run via jax.distributed (implied by JAX_COORDINATOR_ADDRESS)",
    )
    group.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="process 0's address and a free port (default $JAX_COORDINATOR_ADDRESS, else the cluster's)",
    )
    group.add_argument("--num-processes", type=int, default=None, help="default $JAX_NUM_PROCESSES, else the cluster's")
    group.add_argument("--process-id", type=int, default=None, help="default $JAX_PROCESS_ID, else the cluster's")
    group.add_argument(
        "--init-timeout",
        type=int,
        default=300,
        metavar="S",
        help="seconds to wait for every process to connect (default 300)",
    )
    group.add_argument(
        "--heartbeat-timeout",
        type=int,
        default=100,
        metavar="S",
        help="seconds without a heartbeat after which a process counts as dead (default 100)",
    )
    try:
        add_config_flags(ap, systems=[s for s in (system_arg(argv), recorded_system(argv)) if s])
    except (ValueError, TypeError) as e:  # a system of the user's that cannot be loaded
        print(f"error: --system: {e}", file=sys.stderr)
        return 2
    args = ap.parse_args(argv)
    resume = args.resume or args.resume_from is not None
    try:
        config = build_config(args)
        name = args.name or run_name(config)
        run_dir = f"{args.runs_dir}/{name}"
        if resume and os.path.exists(f"{run_dir}/config.json"):  # else --resume starts the run
            # resume keeps the saved config, with this command line's flags on top
            config = config_from_args(
                args, read_config(run_dir, complete=True).replace(**({"num_seeds": args.seeds} if args.seeds else {}))
            )
    except CheckpointError as e:  # the run directory's fault, not the command line's: no usage
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        ap.error(str(e))
    distributed = args.distributed or args.coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    launched = dist.multi_process_launch(args.num_processes, args.process_id)
    if launched and not distributed:
        ap.error(
            f"this looks like one of several processes ({launched}) but --distributed is not set: each would "
            f"train alone into {run_dir} and overwrite the others' files; add --distributed (and "
            f"--coordinator HOST:PORT if the launcher is not one JAX detects)"
        )
    if distributed:
        try:  # before anything touches a JAX backend (the config above does not)
            dist.initialize(
                args.coordinator,
                args.num_processes,
                args.process_id,
                timeout_s=args.init_timeout,
                heartbeat_s=args.heartbeat_timeout,
            )
        except dist.DistributedError as e:
            fail(e)
    dev = jax.devices()[0]
    layout = f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""
    if dist.is_primary():
        print(
            f"run {run_dir}: {config.variant}, N={config.num_agents}, {config.num_seeds} seed(s), "
            f"{config.num_updates} updates x {config.steps_per_update} env steps, on {len(jax.devices())} x "
            f"{getattr(dev, 'device_kind', dev.platform)}{layout}",
            flush=True,
        )
    t0 = time.perf_counter()
    try:
        _, rows = train_run(
            config,
            run_dir,
            resume=resume,
            progress=not args.no_progress,
            on_nonfinite=args.on_nonfinite,
            resume_from=args.resume_from,
        )
    except (dist.StartupError, CheckpointError, NonFiniteError) as e:
        # raised by every process alike at start-up, so the normal exit's shutdown barrier passes
        print(f"error: {e}", file=sys.stderr)
        return 2
    except dist.DistributedError as e:
        fail(e)
    except Exception:  # noqa: BLE001 - one process's failure: leave at once, so that the others notice
        if jax.process_count() == 1:
            raise
        traceback.print_exc()
        fail(f"process {jax.process_index()} failed (traceback above)")
    if not dist.is_primary():
        return 0
    last = [r for r in rows if r["update"] == rows[-1]["update"]] if rows else []
    if last:
        mean = sum(r["episode_return"] for r in last) / len(last)
        print(
            f"done in {time.perf_counter() - t0:.0f} s: final episode return {mean:.2f} (mean over seeds); "
            f"see {run_dir}/learning_curve.png"
        )
    return 0


def fail(error):
    """Report a multi-process failure and leave at once: a normal exit would run
    ``jax.distributed.shutdown``, whose barrier waits (up to minutes) for processes that are gone
    or stuck, and the others would only notice this one's end when that barrier gave up."""
    print(f"error: {error}", file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(3)


if __name__ == "__main__":
    sys.exit(main())
