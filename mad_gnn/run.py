"""Driving a training run on the host: segments, checkpoints, resume, progress, metrics, plots.

The compiled program is ``jax.vmap(trainer.run)`` over seeds, sharded over ``jax.devices()``
along the seed axis. The host runs it in segments of ``checkpoint_every`` updates and saves an
orbax checkpoint after each, written while the next segment trains (``checkpoint.Saver``), so a
killed run resumes from its last complete checkpoint (the last segment's, or the one before it if
that one's write was under way) and, on the same machine, continues bit-identically (the PRNG key
is part of the checkpointed state); the metrics logged past that checkpoint are dropped on resume.

Multi-process (several hosts, or processes on one): every process runs the same script after
``mad_gnn.distributed.initialize`` (``--distributed`` on the command line). ``jax.devices()`` then
spans every process, the seed axis is sharded over all of them (the seed count must be a
multiple of the global device count), the processes first check that they agree on the run
(config, run directory, checkpoints seen), metrics are gathered to the host and process 0 alone
writes config.json, metrics.jsonl, plots and the progress bar; every process writes its own
shards of each orbax checkpoint, so the run directory must be on a filesystem all hosts share.
"""

from __future__ import annotations

import contextlib
import functools
import json
import pathlib
import shutil
import sys
import threading
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mad_gnn import checkpoint as ckpt
from mad_gnn import distributed as dist
from mad_gnn import run_lock
from mad_gnn.config import TrainConfig
from mad_gnn.ppo import make_trainer

# learning_curve.png is redrawn at most this often (and at the end): a redraw costs 0.35-0.4 s
PLOT_EVERY_S = 30.0


class Progress:
    """A progress bar with ETA and the latest return, fed by the in-program host callback."""

    def __init__(self, total_updates: int, num_seeds: int, start: int = 0, stream=sys.stderr, enabled=True):
        self.total, self.num_seeds, self.start = total_updates, num_seeds, start
        self.stream, self.enabled = stream, enabled
        self.lock = threading.Lock()
        self.pending: dict[int, dict[int, float]] = {}
        self.done = start
        self.t0 = None
        self.last_return = float("nan")

    def __call__(self, run_id, metrics):
        with self.lock:
            u = int(metrics["update"])
            row = self.pending.setdefault(u, {})
            row[int(run_id)] = float(metrics["episode_return"])
            if len(row) == self.num_seeds:  # every seed finished update u
                self.done = u
                self.last_return = float(np.mean(list(row.values())))
                del self.pending[u]
                self.render()

    def render(self, final=False):
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.t0 is None:
            self.t0 = now
            self.t0_done = self.done
        rate = (self.done - self.t0_done) / max(now - self.t0, 1e-9)
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        frac = self.done / max(self.total, 1)
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        eta_s = "--:--" if not np.isfinite(eta) else time.strftime("%H:%M:%S", time.gmtime(eta))
        self.stream.write(f"\r[{bar}] update {self.done}/{self.total}  ETA {eta_s}  return {self.last_return:9.2f}")
        if final:
            self.stream.write("\n")
        self.stream.flush()


def metrics_rows(metrics: dict, num_seeds: int, wall_time: float, updates: Optional[int] = None) -> list[dict]:
    """Stacked metrics (seeds, updates) -> one JSON-able dict per update and seed, for the first
    ``updates`` updates (default all: the rest of a shorter segment's are the skipped ones)."""
    host = jax.device_get(metrics)
    n = np.asarray(host["update"]).shape[1] if updates is None else updates
    rows = []
    for i in range(n):
        for s in range(num_seeds):
            r = {k: v[s, i].item() for k, v in host.items()}
            r.update(seed=s, wall_time=wall_time)
            rows.append(r)
    return rows


def curve_metrics(config: TrainConfig) -> tuple[str, ...]:
    """What a run's learning curve draws: the return, the system's ``curve_metrics`` (default every
    episode metric it reports) and the approximate KL."""
    system = config.network_system
    own = system.curve_metrics
    if own is None:
        own = system.episode_metric_names(config.env)
    return ("episode_return", *own, "approx_kl")


def plot_learning_curve(
    rows: list[dict], path: pathlib.Path, title: str = "", metrics: tuple[str, ...] = ("episode_return", "approx_kl")
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        return
    keys = [k for k in metrics if k in rows[0]]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.4), squeeze=False)
    steps = sorted({r["env_steps"] for r in rows})
    for ax, key in zip(axes[0], keys):
        by = {s: [r[key] for r in rows if r["env_steps"] == s] for s in steps}
        mean = np.array([np.mean(by[s]) for s in steps])
        std = np.array([np.std(by[s]) for s in steps])
        ax.plot(steps, mean)
        ax.fill_between(steps, mean - std, mean + std, alpha=0.3)
        ax.set_xlabel("env steps")
        ax.set_title(key.replace("_", " "))
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _tensorboard_writer(run_dir: pathlib.Path):
    """A SummaryWriter if tensorboardX (or torch's) is installed, else None. Optional dependency."""
    for mod in ("tensorboardX", "torch.utils.tensorboard"):
        try:
            module = __import__(mod, fromlist=["SummaryWriter"])
            return module.SummaryWriter(str(run_dir / "tensorboard"))
        except Exception:  # noqa: BLE001 - not installed, or broken install
            continue
    return None


def seed_sharding(num_seeds: int) -> Optional[NamedSharding]:
    """Shard the leading seed axis over every device when it divides evenly (else None: one device).
    With several processes there is no one-device fallback: an uneven count raises ``ValueError``."""
    devices = jax.devices()
    if jax.process_count() > 1 and num_seeds % len(devices):
        raise ValueError(
            f"TrainConfig.num_seeds ({num_seeds}) must be a multiple of the global device count "
            f"({len(devices)} = {jax.process_count()} processes x {jax.local_device_count()} devices) "
            "in a multi-process run"
        )
    if len(devices) <= 1 or num_seeds % len(devices):
        return None
    return NamedSharding(Mesh(np.array(devices), ("seeds",)), PartitionSpec("seeds"))


_ACTIVE_PROGRESS: list = [None]


def _progress_dispatch(run_id, metrics):
    """The host callback compiled into cached programs; forwards to the running bar."""
    bar = _ACTIVE_PROGRESS[0]
    if bar is not None:
        bar(run_id, metrics)


def _program_key(config: TrainConfig) -> TrainConfig:
    """Fields that never change the compiled update are normalised away, so resuming with a longer
    budget (or another seed count) in the same process reuses the compiled program."""
    fixed = {"checkpoint_every": 1, "keep_checkpoints": 1, "num_seeds": 1, "seed": 0}
    if not config.anneal_lr:  # the LR schedule is the only use of the budget inside the program
        fixed["total_env_steps"] = config.steps_per_update
    return config.replace(**fixed)


@functools.lru_cache(maxsize=8)
def _programs(key: TrainConfig, progress: bool, compiler_options: tuple):
    trainer = make_trainer(key, callback=_progress_dispatch if progress else None)
    init = jax.jit(jax.vmap(trainer.init))

    @functools.lru_cache(maxsize=4)
    def segment(length: int):
        def many(s, rid, active):
            return jax.vmap(lambda s, rid: trainer.run(s, length, rid, active))(s, rid)

        def one(s, rid, active):
            # a single seed runs unbatched: XLA:CPU runs the vmapped program with a batch of 1
            # about 1.2x slower (its kernels are chosen by shape; experiments/benchmarks/train.py)
            out = trainer.run(jax.tree.map(lambda x: x[0], s), length, rid[0], active)
            return jax.tree.map(lambda x: x[None], out)

        # ``active`` (<= length) of the ``length`` updates run: a shorter last segment reuses the program
        return jax.jit(
            lambda s, rid, active: (one if rid.shape[0] == 1 else many)(s, rid, jnp.asarray(active, jnp.int32)),
            compiler_options=dict(compiler_options) or None,
        )

    return trainer, init, segment


def programs(config: TrainConfig, progress: bool = False, compiler_options: Optional[dict] = None):
    """The compiled pieces ``train_run`` uses, cached per program: ``(trainer, init, segment)`` with
    ``init = jit(vmap(trainer.init))`` over ``(keys, num_agents)`` and ``segment(length) =
    jit(vmap(run length updates))`` over ``(states, run_ids, active)``, which runs the first
    ``active`` of those updates (unbatched inside for one seed; the metrics of the rest are zeros). Sweeps, tests and
    resumes that
    share a config (up to the budget, seed and seed count) share one compilation.
    ``compiler_options``: XLA options for the segment program (``jax.jit(compiler_options=...)``),
    e.g. full optimisation for a run inside a process whose ``XLA_FLAGS`` favour compile time (the
    tests); part of the cache key."""
    options = tuple(sorted((compiler_options or {}).items()))
    return _programs(_program_key(config), progress, options)


def _resume_step(run_dir: pathlib.Path, like, resume_from: Optional[int]) -> int:
    """The checkpoint a resume starts from, verified whole against ``like``: ``resume_from`` or
    the latest. A damaged one raises ``DamagedCheckpointError`` naming it and the newest complete
    checkpoint before it (the one to pass as ``resume_from``)."""
    steps = ckpt.all_steps(run_dir)
    if resume_from is not None and resume_from not in steps:
        raise ckpt.CheckpointError(
            f"{run_dir} has no complete checkpoint {resume_from} to resume from "
            f"(complete: {', '.join(map(str, steps)) if steps else 'none'})"
        )
    step = steps[-1] if resume_from is None else resume_from
    try:
        ckpt.verify(run_dir, step, like)
    except ckpt.DamagedCheckpointError as e:
        older = ckpt.newest_complete(run_dir, like, before=step)
        hint = (
            "no earlier checkpoint is complete"
            if older is None
            else f"the newest complete checkpoint is {older}: resume from it with --resume-from {older} "
            f"(resume_from={older})"
        )
        raise ckpt.DamagedCheckpointError(
            run_dir, step, f"{e.what}; {hint}; nothing in the run directory was changed"
        ) from None
    return step


class NonFiniteError(RuntimeError):
    """A seed's loss or parameters became NaN/inf; the run stopped before checkpointing that state."""


def _one_writer(train):
    """``train`` (``train_run``) holding its run directory's lock (``run_lock.hold``) for the whole
    run, taken before anything in the directory is read or written; in a multi-process run, by
    process 0 alone (every process of it is the same run)."""

    @functools.wraps(train)
    def holding(config, run_dir, *args, **kwargs):
        with run_lock.hold(run_dir) if dist.is_primary() else contextlib.nullcontext():
            return train(config, run_dir, *args, **kwargs)

    return holding


class _RunContext(NamedTuple):
    """What the steps of ``train_run`` share. ``primary``: this is process 0, which alone writes
    config.json, metrics.jsonl, plots and logs (``say`` is ``log`` there, silent elsewhere)."""

    config: TrainConfig
    run_dir: pathlib.Path
    multi: bool  # several processes
    primary: bool
    say: Callable[[str], None]


def _team_sizes(config: TrainConfig, num_agents: Optional[np.ndarray]) -> np.ndarray:
    """The per-seed team sizes, (num_seeds,) int32: ``num_agents`` checked, or ``config.num_agents`` for all."""
    S = config.num_seeds
    n = np.full((S,), config.num_agents, np.int32) if num_agents is None else np.asarray(num_agents, np.int32)
    if n.shape != (S,) or int(n.max()) > config.env.max_agents or int(n.min()) < 1:
        raise ValueError(f"num_agents must hold {S} team sizes in [1, env.max_agents={config.env.max_agents}], got {n}")
    return n


def _check_processes_agree(
    ctx: _RunContext, existing: Optional[int], *, n, resume, resume_from, stop_after_updates, on_nonfinite
) -> None:
    """Before anything is written or compiled: every process must be about to run the same thing,
    into the same run directory, which every host sees (``distributed.check_agreement``)."""
    dist.check_agreement(
        {
            **ctx.config.to_flat(),
            "run_dir": str(ctx.run_dir),
            "resume": resume,
            "resume_from": resume_from,
            "num_agents": n.tolist(),
            "stop_after_updates": stop_after_updates,
            "latest checkpoint": existing,
            "on_nonfinite": on_nonfinite,
        },
        hints={
            "latest checkpoint": "the run directory must be on a filesystem every host shares",
            "run_dir": "give every process the same --runs-dir and --name",
        },
    )
    dist.check_shared_dir(ctx.run_dir)  # a fresh run too, before anything is written into it


def _check_resumable(ctx: _RunContext, existing: Optional[int], resume: bool, resume_from: Optional[int]) -> None:
    """Refuse a run directory that holds checkpoints unless resuming, ``resume_from`` where there is
    no checkpoint, and a resume whose config is incompatible with the run's."""
    run_dir = ctx.run_dir
    if existing is not None and not resume:
        raise ckpt.CheckpointError(
            f"{run_dir} already holds checkpoints (latest update {existing}); "
            "pass resume=True (--resume) to continue it, or choose another run name"
        )
    if resume_from is not None and existing is None:
        raise ckpt.CheckpointError(
            f"no complete checkpoint in {run_dir / 'checkpoints'} to resume from (resume_from={resume_from})"
        )
    if existing is not None:
        ckpt.check_compatible(ckpt.read_config(run_dir, complete=True), ctx.config)


def _run_sharding(ctx: _RunContext) -> Optional[NamedSharding]:
    """``seed_sharding`` of the run's seeds; in a multi-process run an uneven count is a ``StartupError``."""
    try:
        return seed_sharding(ctx.config.num_seeds)
    except ValueError as e:
        if ctx.multi:
            raise dist.StartupError(str(e)) from None
        raise


def _seed_inputs(config: TrainConfig, n: np.ndarray, sharding: Optional[NamedSharding]):
    """``(keys, num_agents, run_ids)`` of the seeds, placed where ``init`` and the segments run."""
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds))
    run_ids = np.arange(config.num_seeds)
    if sharding is not None:  # each process places its own devices' seeds; init runs where they live
        return tuple(dist.global_array(x, sharding) for x in (keys, n, run_ids))
    # device arrays, as a sweep calling ``programs`` passes them: numpy inputs compile the segment again
    return jnp.asarray(keys), jnp.asarray(n), jnp.asarray(run_ids, jnp.int32)


def _set_aside_later(ctx: _RunContext, start: int, resume_from: Optional[int]) -> None:
    """Move the checkpoints past the resumed one ``start`` (and a copy of metrics.jsonl) into
    ``superseded/`` (``checkpoint.set_aside``); with several processes, every one has looked before
    process 0 moves them, and saves into checkpoints/ as process 0 left it."""
    later = [s for s in ckpt.all_steps(ctx.run_dir) if s > start]
    what = "the moving aside of the checkpoints past the resumed one"
    if ctx.multi and resume_from is not None:  # every process has looked before process 0 moves them
        dist.gather(np.zeros(1, np.uint8), what)
    if later and ctx.primary:
        aside = ckpt.set_aside(ctx.run_dir, later, start)
        ctx.say(
            f"moved checkpoint(s) {', '.join(map(str, later))}, past update {start}, and a copy of "
            f"metrics.jsonl to {aside}"
        )
    if ctx.multi and resume_from is not None:  # and every process saves into checkpoints/ as process 0 left it
        dist.gather(np.zeros(1, np.uint8), what)


def _start_state(ctx: _RunContext, init, keys, n, sharding, existing: Optional[int], resume_from: Optional[int]):
    """``(state, start, rows)``: the state the first segment starts from, its update and the metrics
    rows logged up to it. A fresh run writes config.json and an empty metrics.jsonl; a resumed one
    (``existing`` checkpoints) restores the verified checkpoint (``_resume_step``), sets the later
    ones aside and drops what a killed segment logged past it. Refusals come before anything
    compiles or is written."""
    run_dir = ctx.run_dir
    start, logged = 0, []
    if existing is not None:  # refused before anything compiles or is written
        start = _resume_step(run_dir, jax.eval_shape(init, keys, n), resume_from)
        logged = ckpt.read_metrics(run_dir, fields=("update", "seed"))
        _set_aside_later(ctx, start, resume_from)
    state = init(keys, n)
    if sharding is not None:
        state = jax.device_put(state, sharding)
        ctx.say(
            f"seed axis sharded over {len(jax.devices())} devices"
            + (f" in {jax.process_count()} processes" if ctx.multi else "")
        )
    rows: list[dict] = []
    if existing is not None:
        start, state = ckpt.restore(
            run_dir, state, start, check=False
        )  # into the shardings of ``state``; verified above
        if sharding is None:  # orbax returns committed arrays, for which the segment would compile again
            state = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), state)
        rows = [r for r in logged if r["update"] <= start]
        if ctx.primary:
            ckpt.write_metrics(run_dir, rows)  # drop what a killed segment logged past its checkpoint
        ctx.say(f"resumed {run_dir} from update {start}")
    elif ctx.primary:
        ckpt.write_config(run_dir, ctx.config)
        ckpt.write_metrics(run_dir, [])
    return state, start, rows


def _run_segment(ctx: _RunContext, segment_fn, state, run_ids, length: int, what: str):
    """``(state, metrics)`` after the segment's ``length`` updates, finished; a lost peer of a
    multi-process run is named (``distributed.lost_contact``)."""
    try:  # one program for every segment: the last, shorter one runs `length` of its updates
        state, metrics = segment_fn(ctx.config.checkpoint_every)(state, run_ids, np.int32(length))
        jax.block_until_ready(state)
    except Exception as e:  # noqa: BLE001 - a dead peer fails the program's transfers
        if ctx.multi:
            raise dist.lost_contact(what, e) from e
        raise
    return state, metrics


def _log_segment(ctx: _RunContext, new_rows: list[dict], what: str) -> list[int]:
    """Warn of the seeds that became non-finite in the segment (returned) and append its rows to metrics.jsonl."""
    bad = sorted({r["seed"] for r in new_rows if r["nonfinite"]})
    if bad:
        ctx.say(f"warning: non-finite loss or parameters in {what}, seed(s) {bad}")
    if ctx.primary:
        ckpt.append_metrics(ctx.run_dir, new_rows)
    return bad


def _stop_nonfinite(ctx: _RunContext, bar: Progress, saver, bad: list[int], what: str):
    """Raise ``NonFiniteError`` once the previous segment's checkpoint, the last one, is written."""
    bar.render(final=True)
    saver.wait()  # the previous segment's checkpoint, if still being written, is the last one
    last = ckpt.latest_step(ctx.run_dir)
    raise NonFiniteError(
        f"seed(s) {bad} of {ctx.run_dir} became non-finite in {what}; their metrics are logged and this "
        f"segment's state was not saved, so the last checkpoint is "
        f"{'none' if last is None else f'update {last}'}. Look at approx_kl and entropy before it. "
        f"--on-nonfinite continue keeps the other seeds going, but then the non-finite state is "
        f"checkpointed and rotates the older checkpoints away (keep_checkpoints)"
    )


def _save(ctx: _RunContext, saver, u: int, state) -> None:
    """Checkpoint update ``u``; a lost peer of a multi-process run is named (``distributed.lost_contact``)."""
    try:
        saver.save(u, state)
    except Exception as e:  # noqa: BLE001 - orbax's barriers fail when a peer has died
        if ctx.multi:
            raise dist.lost_contact(f"the checkpoint of update {u}", e) from e
        raise


def _write_scalars(writer, new_rows: list[dict]) -> None:
    """Seed 0's numeric metrics of the segment to tensorboard, against env steps."""
    for r in new_rows:
        if r["seed"] == 0:
            for k, v in r.items():
                if isinstance(v, (int, float)):
                    writer.add_scalar(k, v, r["env_steps"])
    writer.flush()


def _train_segments(
    ctx: _RunContext, segment_fn, state, run_ids, start: int, rows: list[dict], total, bar, on_nonfinite
):
    """Segments of ``checkpoint_every`` updates from update ``start`` to ``total``. After each: its
    metrics gathered, logged and checked for non-finite seeds, its state checkpointed, tensorboard
    scalars and (at most every ``PLOT_EVERY_S``, and at the end) the learning curve. ``(state, rows)``."""
    config, run_dir, multi, primary = ctx.config, ctx.run_dir, ctx.multi, ctx.primary
    S = config.num_seeds
    writer = _tensorboard_writer(run_dir) if primary else None
    bar.done = start
    # wall_time counts on from the last logged update, so a resumed run's minutes to a return stay right
    t_start = time.perf_counter() - (rows[-1].get("wall_time", 0.0) if rows else 0.0)
    u = start
    plotted = -np.inf
    curves = curve_metrics(config) if primary else ()
    # One process writes each checkpoint while the next segment trains (a write is 0.6-0.9 s of
    # orbax's work, a 2-update segment at N = 5 4-5 s); several processes write in the foreground, so
    # that a lost peer fails the save that waits for it and no write is left open behind an error.
    with ckpt.Saver(run_dir, config.keep_checkpoints, background=not multi) as saver:
        while u < total:
            length = min(config.checkpoint_every, total - u)
            what = f"updates {u + 1}..{u + length}"
            state, metrics = _run_segment(ctx, segment_fn, state, run_ids, length, what)
            u += length
            if multi:
                metrics = dist.gather(metrics, f"the gather of the metrics of {what}")
            new_rows = metrics_rows(metrics, S, time.perf_counter() - t_start, updates=length)
            if multi:
                bar.done, bar.last_return = u, float(np.mean([r["episode_return"] for r in new_rows[-S:]]))
                bar.render()
            bad = _log_segment(ctx, new_rows, what)
            rows += new_rows
            if bad and on_nonfinite == "stop":
                _stop_nonfinite(ctx, bar, saver, bad, what)
            _save(ctx, saver, u, state)
            if writer is not None:
                _write_scalars(writer, new_rows)
            if primary and (u >= total or time.perf_counter() - plotted >= PLOT_EVERY_S):
                plot_learning_curve(
                    rows,
                    run_dir / "learning_curve.png",
                    title=f"{config.variant}, N={config.num_agents}",
                    metrics=curves,
                )
                plotted = time.perf_counter()
    return state, rows


@_one_writer
def train_run(
    config: TrainConfig,
    run_dir,
    resume: bool = False,
    progress: bool = True,
    num_agents: Optional[np.ndarray] = None,
    log: Callable[[str], None] = print,
    stop_after_updates: Optional[int] = None,
    on_nonfinite: str = "stop",
    compiler_options: Optional[dict] = None,
    resume_from: Optional[int] = None,
):
    """Train ``config.num_seeds`` seeds (one program), checkpointing into ``run_dir``.

    ``resume``: continue from the latest checkpoint, which must be whole: a damaged one (a file cut
    short, missing or unreadable) raises ``checkpoint.DamagedCheckpointError`` naming it and the
    newest complete one, and nothing in ``run_dir`` changes. ``resume_from``: continue from the
    checkpoint of this update instead (implies ``resume``); the checkpoints after it are moved,
    with a copy of metrics.jsonl, into ``run_dir/superseded/`` (``checkpoint.set_aside``), never deleted.

    ``num_agents``: optional per-seed team sizes (data; default ``config.num_agents`` for all).
    ``stop_after_updates``: stop after this many updates in total (for tests of resume).
    ``on_nonfinite``: ``"stop"`` (default) raises ``NonFiniteError`` after a segment in which any seed's
    loss or parameters became non-finite, having logged that segment's metrics but *not* saved its
    state, so the last checkpoint is the last finite one (rotation would otherwise delete every
    good checkpoint within ``keep_checkpoints`` segments); ``"continue"`` only warns.
    ``compiler_options``: passed to ``programs`` for the segment program.
    Returns ``(state, rows)``: the final vmapped ``RunnerState`` and all metrics rows (with several
    processes the state is a global array, of which each process holds its devices' seeds, and
    every process returns all rows). A multi-process run whose processes disagree, or that loses
    one of them, raises ``distributed.DistributedError``.

    One process at a time trains into ``run_dir``: another that holds it (``run_lock``) is named by
    a ``run_lock.RunLockedError`` (a ``CheckpointError``), raised before anything is read or written.
    """
    run_dir = pathlib.Path(run_dir)
    if on_nonfinite not in ("stop", "continue"):
        raise ValueError(f"on_nonfinite must be 'stop' or 'continue', got {on_nonfinite!r}")
    multi, primary = jax.process_count() > 1, dist.is_primary()
    ctx = _RunContext(config, run_dir, multi, primary, say=log if primary else (lambda _: None))
    n = _team_sizes(config, num_agents)
    resume = resume or resume_from is not None
    existing = ckpt.latest_step(run_dir)
    if multi:
        _check_processes_agree(
            ctx,
            existing,
            resume=resume,
            resume_from=resume_from,
            n=n,
            stop_after_updates=stop_after_updates,
            on_nonfinite=on_nonfinite,
        )
    _check_resumable(ctx, existing, resume, resume_from)
    sharding = _run_sharding(ctx)

    # Only process 0 draws the bar. With several processes the program has no host callback (it
    # would move every update's metrics to device 0 inside the program, across processes) and the
    # bar moves once per segment, from the gathered metrics.
    bar = Progress(config.num_updates, config.num_seeds, enabled=progress and primary)
    _ACTIVE_PROGRESS[0] = bar if progress and not multi else None
    _, init, segment_fn = programs(config, progress and not multi, compiler_options)
    keys, n, run_ids = _seed_inputs(config, n, sharding)
    state, start, rows = _start_state(ctx, init, keys, n, sharding, existing, resume_from)

    total = config.num_updates if stop_after_updates is None else min(config.num_updates, stop_after_updates)
    state, rows = _train_segments(ctx, segment_fn, state, run_ids, start, rows, total, bar, on_nonfinite)
    bar.render(final=True)
    return state, rows


def params_of_seed(state, seed: int = 0):
    """The (actor and critic) parameters of one seed of a vmapped ``RunnerState``."""
    return jax.tree.map(lambda x: x[seed], state.params)


@functools.lru_cache(maxsize=16)
def _state_shapes(config: TrainConfig):
    """The shapes and dtypes of a run's vmapped ``RunnerState`` (``jax.eval_shape``: nothing runs)."""
    keys = jax.eval_shape(lambda: jax.random.split(jax.random.PRNGKey(0), config.num_seeds))
    return jax.eval_shape(jax.vmap(make_trainer(config).init), keys)


def load_run(run_dir, step: Optional[int] = None):
    """``(config, vmapped RunnerState, update)`` of a run directory's checkpoint at ``step`` (default:
    the latest), on the host; the state's leaves have a leading axis of ``config.num_seeds``. A
    damaged or mismatched run directory raises ``checkpoint.CheckpointError`` (one line, naming
    the file or checkpoint); nothing is written."""
    config = ckpt.read_config(run_dir, complete=True)
    like = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), _state_shapes(config))
    step, state = ckpt.restore(run_dir, like, step)
    return config, state, step


def extract_seed(run_dir, seed: int, out_dir, step: Optional[int] = None) -> pathlib.Path:
    """Write seed ``seed`` of a multi-seed run as a run directory of its own (``num_seeds`` 1): its
    state at ``step`` (default: the latest checkpoint), its metrics up to there (as seed 0), the
    config and the learning curve. The result evaluates, and a resume continues seed ``seed``'s
    own stream (the PRNG key is part of the state), to the rounding by which the one-seed program
    differs from the batched one. ``out_dir`` must not exist yet (nothing is ever overwritten);
    the config's ``num_agents`` is that seed's team size."""
    run_dir, out_dir = pathlib.Path(run_dir), pathlib.Path(out_dir)
    num_seeds = ckpt.read_config(run_dir, complete=True).num_seeds
    if not 0 <= seed < num_seeds:
        raise ValueError(f"seed must be in [0, {num_seeds}) for {run_dir}, got {seed}")
    if out_dir.exists():
        raise ckpt.CheckpointError(f"{out_dir} exists already; choose a new directory (nothing is overwritten)")
    config, state, step = load_run(run_dir, step)
    one = jax.tree.map(lambda x: np.asarray(x)[seed : seed + 1], state)
    n = int(one.num_agents[0])
    config = config.replace(num_seeds=1, num_agents=n, keep_checkpoints=1)
    rows = [
        {**r, "seed": 0}
        for r in ckpt.read_metrics(run_dir, fields=("update", "seed"))
        if r["seed"] == seed and r["update"] <= step
    ]
    ckpt.write_config(out_dir, config)
    ckpt.write_metrics(out_dir, rows)
    ckpt.save(out_dir, step, one, keep=1)
    plot_learning_curve(
        rows,
        out_dir / "learning_curve.png",
        metrics=curve_metrics(config),
        title=f"{config.variant}, N={n}, seed {seed} of {run_dir.name}",
    )
    return out_dir


def swap_in(target: pathlib.Path, write: Callable[[pathlib.Path], object]) -> None:
    """Replace the folder ``target`` by what ``write(new)`` puts in a fresh folder ``new`` beside it,
    swapped in only once written: a failure leaves ``target`` as it was."""
    target = pathlib.Path(target)
    new, old = target.with_name(f".{target.name}.new"), target.with_name(f".{target.name}.old")
    for stale in (new, old):
        shutil.rmtree(stale, ignore_errors=True)
    write(new)
    if target.exists():
        target.rename(old)
    new.rename(target)
    shutil.rmtree(old, ignore_errors=True)


def copy_run(src, dest, update: Optional[int] = None) -> Optional[int]:
    """Copy a run to ``dest``: its config, its checkpoint at ``update`` (default: the latest that
    ``checkpoint.verify`` accepts) and its metrics up to that update, as a run directory that
    ``train --resume`` continues. For moving a run to another machine or disk, or for keeping a run
    under way somewhere that outlives its machine; safe while the run trains (orbax renames a
    checkpoint into place only once complete).

    Nothing is lost: the checkpoint is verified before it is copied (a damaged one raises
    ``CheckpointError`` naming the file), ``dest`` is written beside itself and swapped in whole,
    and a ``dest`` that holds anything but an older copy of the same run is refused. Returns the
    update copied, or ``None`` where ``dest`` is at or past it already (left as it is)."""
    src, dest = pathlib.Path(src).expanduser(), pathlib.Path(dest).expanduser()
    config = ckpt.read_config(src, complete=True)
    like = _state_shapes(config)
    if update is None:
        update = ckpt.newest_complete(src, like)
        if update is None:
            raise ckpt.CheckpointError(f"{src}: no complete checkpoint to copy")
    elif update not in ckpt.all_steps(src):
        raise ckpt.CheckpointError(f"{src}: no checkpoint at update {update} (it has {ckpt.all_steps(src)})")
    else:
        ckpt.verify(src, update, like)
    if dest.exists():
        if not (dest / "config.json").exists():
            if any(dest.iterdir()):
                raise ckpt.CheckpointError(f"{dest} exists and is not a run directory; choose a new destination")
        elif json.loads((dest / "config.json").read_text()) != json.loads((src / "config.json").read_text()):
            raise ckpt.CheckpointError(
                f"{dest} holds another run (its config.json differs from {src}'s); choose a new destination"
            )
        elif (ckpt.latest_step(dest) or 0) >= update:
            return None

    def write(new: pathlib.Path) -> None:
        (new / "checkpoints").mkdir(parents=True)
        shutil.copy2(src / "config.json", new / "config.json")
        if (src / "metrics.jsonl").exists():  # the rows past the checkpoint go, as a resume drops them
            lines = [line for line in (src / "metrics.jsonl").read_text().splitlines() if line.strip()]
            try:
                lines = [line for line in lines if json.loads(line)["update"] <= update]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise ckpt.CheckpointError(
                    f"{src}/metrics.jsonl: a line without an update ({e}); nothing was copied"
                ) from None
            (new / "metrics.jsonl").write_text("".join(line + "\n" for line in lines))
        shutil.copytree(src / "checkpoints" / str(update), new / "checkpoints" / str(update))

    dest.parent.mkdir(parents=True, exist_ok=True)
    swap_in(dest, write)
    return update
