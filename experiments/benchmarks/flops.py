"""The work budget of PPO, measured: FLOPs and bytes per part (XLA's cost analysis), the rate each
part achieves, and the same machine's rate on a large float32 matmul in the same run (the
practical ceiling).

Parts, each compiled alone with ``jax.jit(fn).lower(*args).compile()`` at the given config:
  actor fwd         the actor's part of the loss on one minibatch, as ``trainer.loss`` computes it:
                    ``policy.evaluate_sequence`` over the minibatch's episodes, clipped ratio,
                    entropy bonus
  actor fwd+bwd     ``value_and_grad`` of it with respect to the actor's parameters
  critic fwd        the critic's part of the loss (values of every step, Huber to the targets)
  critic fwd+bwd    ``value_and_grad`` of it with respect to the critic's parameters
  grad step         what the trainer runs per minibatch: ``value_and_grad(trainer.loss)``, the
                    clipped Adam of both, the parameter update
  rollout           ``trainer.rollout``: ``num_envs`` episodes, env + one actor step per t
  advantages        ``trainer.advantages``: the critic on every stored step, GAE, value norm
  update            ``trainer.update``: one whole PPO update (rollout, advantages and
                    ``update_epochs`` x ``num_minibatches`` grad steps)
A minibatch part runs ``update_epochs * num_minibatches`` times per update; per env step divides
an update's total by ``steps_per_update`` (times the number of seeds).

Loops: XLA's cost analysis counts the body of a while loop once, whatever its trip count (a scan
of 25 steps reports the FLOPs of one). The numbers reported multiply each ``lax.scan`` body by its
length: each body is compiled alone (after the same dead-code elimination as its program) and its
cost analysis, corrected for the loops nested in it, replaces the one copy XLA counted. The raw
figure is kept ("XLA raw"). The correction is checked on the HLO before XLA's optimisations,
where it can be exact: against the count with every scan unrolled (every part but the update;
``--check-unrolled`` adds it, whose unrolled HLO is large). Bytes accessed are per-buffer traffic
as XLA estimates it for each kernel (fusion changes them; a loop body compiled alone reads and
writes its carry each step). Where XLA already counts a loop by its trip count (checked on a
scan of matmuls first), its figures are used as they are.

Rates: median of ``--repeats`` runs of the compiled executable (compile excluded), so the same
program whose cost was analysed is timed. The matmul ceiling is measured before and after the
parts; the better of the two is the ceiling. Writes experiments/results/flops.json
(``flops_<system>.json`` for another ``--system``; ``--out`` elsewhere).
"""

from __future__ import annotations

import argparse
import datetime
import time
from functools import partial

import jax
import jax.numpy as jnp
import optax
from jax._src.interpreters import partial_eval as pe
from jax.extend.core import ClosedJaxpr, jaxpr_as_fun, jaxprs_in_params

from envs import registry
from experiments.benchmarks import compile_cold
from experiments.benchmarks.timing import time_median
from experiments.common import machine, print_table, write_json
from mad_gnn.config import TrainConfig
from mad_gnn.loss import masked_mean
from mad_gnn.ppo import _optimizer, make_trainer

KEYS = ("flops", "bytes accessed", "transcendentals")
# what a cost analysis may hold (some backends also estimate a time); the keys absent are reported
EXPECTED = KEYS + ("optimal_seconds",)


# --------------------------------------------------------------------------------------------
# XLA's cost analysis, with loops counted by their trip counts


def xla_cost(stage) -> dict:
    """``stage.cost_analysis()`` (a compiled or a lowered program) as one dict: some JAX versions
    return a list of one dict."""
    ca = stage.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return dict(ca or {})


def _lower_closed(closed: ClosedJaxpr):
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in closed.in_avals]
    return jax.jit(jaxpr_as_fun(closed)).lower(*specs)


def compiled_cost(closed: ClosedJaxpr) -> dict:
    return xla_cost(_lower_closed(closed).compile())


def lowered_cost(closed: ClosedJaxpr) -> dict:
    """The cost of the HLO as JAX emits it, before XLA's optimisations (no fusion)."""
    return xla_cost(_lower_closed(closed))


def _scan_copies(length: int, unroll) -> int:
    """How many copies of a scan's body XLA sees (and so counts) in its lowering."""
    if unroll is True or (not isinstance(unroll, bool) and int(unroll) >= length):
        return length
    u = max(1, int(unroll))
    return u + (length % u)


def _add(acc: dict, more: dict, scale: float = 1.0) -> None:
    for k in KEYS:
        acc[k] += scale * more.get(k, 0.0)


def loop_correction(jaxpr, notes: set, cache: dict, cost=compiled_cost) -> dict:
    """What XLA's count of ``jaxpr`` misses, per key: for every ``scan`` (also inside calls and
    other scans), ``length`` copies of its body's true cost in place of the copies XLA counted.
    ``cost(closed_jaxpr)`` is a body's cost analysis (compiled alone, by default); ``cache`` keeps
    them by the body's text and input types, so a body met again is not compiled again."""
    out = {k: 0.0 for k in KEYS}
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "scan":
            body = eqn.params["jaxpr"]
            key = (str(body.jaxpr), tuple(map(str, body.in_avals)))
            if key not in cache:
                raw = cost(body)
                true = {k: raw.get(k, 0.0) for k in KEYS}
                _add(true, loop_correction(body.jaxpr, notes, cache, cost))
                cache[key] = (raw, true)
            raw, true = cache[key]
            length = int(eqn.params["length"])
            _add(out, true, length)
            _add(out, raw, -_scan_copies(length, eqn.params.get("unroll", 1)))
        elif name == "cond":
            notes.add("a cond: XLA counts its most expensive branch; loops inside it are not corrected")
        else:
            if name == "while":
                notes.add("a while loop of unknown trip count: its body is counted once")
            for sub in jaxprs_in_params(eqn.params):
                _add(out, loop_correction(sub, notes, cache, cost))
    return out


def unroll_scans(jaxpr):
    """``jaxpr`` with every scan (nested ones too) fully unrolled."""
    eqns = []
    for eqn in jaxpr.eqns:
        params = dict(eqn.params)
        for k, v in params.items():
            if isinstance(v, ClosedJaxpr):
                params[k] = ClosedJaxpr(unroll_scans(v.jaxpr), v.consts)
            elif isinstance(v, tuple) and v and all(isinstance(b, ClosedJaxpr) for b in v):
                params[k] = tuple(ClosedJaxpr(unroll_scans(b.jaxpr), b.consts) for b in v)
        if eqn.primitive.name == "scan":
            params["unroll"] = params["length"]
        eqns.append(eqn.replace(params=params))
    return jaxpr.replace(eqns=eqns)


def _dced(fn, *args) -> ClosedJaxpr:
    """``fn``'s jaxpr after dead-code elimination (what XLA also drops, e.g. unused scan outputs)."""
    closed = jax.make_jaxpr(fn)(*args)
    jaxpr, _ = pe.dce_jaxpr(closed.jaxpr, [True] * len(closed.jaxpr.outvars))
    return closed, jaxpr


def xla_counts_trip_counts(length: int = 8, size: int = 32) -> bool:
    """Whether this XLA already multiplies a loop's body by its trip count (then the correction
    would count the loops twice and is left off): a scan of ``length`` matmuls, counted."""
    a = jnp.ones((size, size), jnp.float32)
    loop = lambda x: jax.lax.scan(lambda c, _: (c @ x, None), x, None, length=length)[0]
    flops = xla_cost(jax.jit(loop).lower(a).compile()).get("flops", 0.0)
    return flops > 1.5 * 2 * size**3


def analyse(fn, *args, cache: dict | None = None, correct: bool = True) -> dict:
    """Compile ``fn`` at ``args``; XLA's cost analysis as reported (``raw``) and with each scan
    counted by its length (``cost``; as reported where ``correct`` is False); the compiled
    executable; the keys XLA left out."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    raw = xla_cost(compiled)
    t0 = time.perf_counter()
    notes: set = set()
    corr = (
        loop_correction(_dced(fn, *args)[1], notes, {} if cache is None else cache)
        if correct
        else {k: 0.0 for k in KEYS}
    )
    cost = {k: (raw[k] + corr[k]) if k in raw else None for k in KEYS}
    return {
        "compiled": compiled,
        "raw": {k: raw.get(k) for k in KEYS},
        "cost": cost,
        "missing": [k for k in EXPECTED if k not in raw],
        "notes": sorted(notes),
        "compile_s": compile_s,
        "loop_analysis_s": time.perf_counter() - t0,
    }


def check_unrolled(fn, *args) -> dict:
    """The loop correction checked where it can be exact: on the HLO before XLA's optimisations,
    the rolled program's count corrected for its loops against the count with every scan
    unrolled. (After optimisation the two are different programs: XLA fuses an unrolled body
    with its neighbours and duplicates cheap producers into several fusions.)"""
    closed, jaxpr = _dced(fn, *args)
    raw = xla_cost(jax.jit(fn).lower(*args))
    corrected = raw.get("flops", 0.0) + loop_correction(jaxpr, set(), {}, lowered_cost)["flops"]
    unrolled = lowered_cost(ClosedJaxpr(unroll_scans(closed.jaxpr), closed.consts)).get("flops")
    return {"flops_lowered_corrected": corrected, "flops_lowered_unrolled": unrolled}


# --------------------------------------------------------------------------------------------
# the parts


def build_parts(config: TrainConfig, seeds: int = 1):
    """``(parts, sizes)``: each part is ``(name, fn, args, count per update)``; with ``seeds`` > 1
    every part is vmapped over a leading seed axis, as training runs them."""
    trainer = make_trainer(config)
    policy = trainer.policy
    B, T, MB = config.num_envs, config.env.episode_length, config.minibatch_envs
    steps_per_grad = config.update_epochs * config.num_minibatches
    resets = jnp.zeros((T,), bool).at[0].set(True)
    evaluate = partial(policy.evaluate_sequence, entropy_kind=config.entropy_bonus)
    values_of = jax.vmap(jax.vmap(policy.value, in_axes=(None, 0)), in_axes=(None, 0))

    def actor_loss(actor, critic, batch):
        """The actor's terms of ``trainer.loss``: clipped policy gradient and entropy bonus."""
        traj, adv, _ = batch
        params = {**actor, "critic": critic}
        mask = traj.obs.agent_mask
        logp, entropy = jax.vmap(evaluate, in_axes=(None, 1, 1, None), out_axes=1)(
            params, traj.obs, traj.record, resets
        )
        ratio = jnp.exp(logp - traj.record.log_prob)
        pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - config.clip_eps, 1 + config.clip_eps) * adv)
        return masked_mean(pg, mask) - config.ent_coef * masked_mean(entropy, mask)

    def critic_loss(critic, actor, batch, value_norm):
        """The critic's term of ``trainer.loss``: Huber loss of the values to the targets."""
        traj, _, targets = batch
        params = {**actor, "critic": critic}
        v_pred = values_of(params, traj.obs)
        v_target = value_norm.normalize(targets) if config.value_norm else targets
        huber = optax.huber_loss(v_pred, v_target, delta=config.huber_delta)
        return config.vf_coef * masked_mean(huber, traj.obs.agent_mask)

    def split(params):
        return {k: v for k, v in params.items() if k != "critic"}, params["critic"]

    def actor_fwd(params, batch):
        actor, critic = split(params)
        return actor_loss(actor, critic, batch)

    def actor_fwd_bwd(params, batch):
        actor, critic = split(params)
        return jax.value_and_grad(actor_loss)(actor, critic, batch)

    def critic_fwd(params, batch, value_norm):
        actor, critic = split(params)
        return critic_loss(critic, actor, batch, value_norm)

    def critic_fwd_bwd(params, batch, value_norm):
        actor, critic = split(params)
        return jax.value_and_grad(critic_loss)(critic, actor, batch, value_norm)

    def grad_step(params, opt_state, batch, value_norm):
        tx = _optimizer(config, params)
        (loss, _), grads = jax.value_and_grad(trainer.loss, has_aux=True)(params, batch, value_norm)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    def setup(key):
        k_init, k_roll, k_time = jax.random.split(key, 3)
        runner = trainer.init(k_init)
        traj = trainer.rollout(runner.params, k_roll, runner.num_agents)
        adv, targets, value_norm, _ = trainer.advantages(runner.params, traj, runner.value_norm)
        batch = jax.tree.map(lambda x: x[:, :MB], (traj, adv, targets))  # one minibatch (T, MB, ...)
        return runner, traj, batch, value_norm, k_time

    keys = jax.random.split(jax.random.PRNGKey(config.seed), seeds)
    runner, traj, batch, value_norm, k_time = jax.jit(jax.vmap(setup))(keys) if seeds > 1 else jax.jit(setup)(keys[0])
    wrap = jax.vmap if seeds > 1 else (lambda f: f)
    p, o, vn, n = runner.params, runner.opt_state, runner.value_norm, runner.num_agents
    parts = [
        ("actor fwd", wrap(actor_fwd), (p, batch), steps_per_grad),
        ("actor fwd+bwd", wrap(actor_fwd_bwd), (p, batch), steps_per_grad),
        ("critic fwd", wrap(critic_fwd), (p, batch, value_norm), steps_per_grad),
        ("critic fwd+bwd", wrap(critic_fwd_bwd), (p, batch, value_norm), steps_per_grad),
        ("grad step", wrap(grad_step), (p, o, batch, value_norm), steps_per_grad),
        ("rollout", wrap(trainer.rollout), (p, k_time, n), 1),
        ("advantages", wrap(trainer.advantages), (p, traj, vn), 1),
        ("update", wrap(lambda r: trainer.update(r)), (runner,), 1),
    ]
    sizes = {
        "num_envs": B,
        "episode_length": T,
        "minibatch_envs": MB,
        "grad_steps_per_update": steps_per_grad,
        "steps_per_update": config.steps_per_update,
        "seeds": seeds,
        "env_steps_per_update": config.steps_per_update * seeds,
    }
    return parts, sizes


# --------------------------------------------------------------------------------------------
# the ceiling


def matmul_ceiling(size: int, repeats: int) -> dict:
    """A jitted float32 ``size x size @ size x size``: its FLOPs (XLA's and 2 n^3), median time, rate."""
    ka, kb = jax.random.split(jax.random.PRNGKey(0))
    a = jax.random.normal(ka, (size, size), jnp.float32)
    b = jax.random.normal(kb, (size, size), jnp.float32)
    compiled = jax.jit(jnp.matmul).lower(a, b).compile()
    flops = xla_cost(compiled).get("flops")
    _, med, runs = time_median(compiled, a, b, repeats=repeats)
    return {
        "size": size,
        "flops_xla": flops,
        "flops_2n3": 2.0 * size**3,
        "s": med,
        "runs_s": runs,
        "gflops_per_s": 2.0 * size**3 / med / 1e9,
    }


# --------------------------------------------------------------------------------------------


def _scaled(v, factor):
    return None if v is None else v * factor


def measure(config: TrainConfig, seeds: int, repeats: int, matmul_size: int, unrolled: bool = False):
    """Every part's cost and rate, between two measurements of the matmul ceiling."""
    log = partial(print, flush=True)
    before = matmul_ceiling(matmul_size, repeats)
    log(f"matmul {matmul_size}^2 float32: {before['gflops_per_s']:.1f} GFLOP/s")
    correct = not xla_counts_trip_counts()
    if not correct:
        log("this XLA counts loop bodies by their trip counts: its figures are used as they are")
    parts, sizes = build_parts(config, seeds)
    steps = sizes["env_steps_per_update"]
    rows, missing, notes, cache = [], {}, {}, {}
    for name, fn, args, count in parts:
        a = analyse(fn, *args, cache=cache, correct=correct)
        _, med, runs = time_median(a["compiled"], *args, repeats=repeats)
        flops, nbytes, trans = (a["cost"][k] for k in KEYS)
        row = {
            "part": name,
            "count": count,
            "ms": med * 1e3,
            "runs_ms": [r * 1e3 for r in runs],
            "compile_s": a["compile_s"],
            "loop_analysis_s": a["loop_analysis_s"],
            "flops_raw": a["raw"]["flops"],
            "bytes_raw": a["raw"]["bytes accessed"],
            "flops": flops,
            "bytes": nbytes,
            "transcendentals": trans,
            "flops_per_update": _scaled(flops, count),
            "bytes_per_update": _scaled(nbytes, count),
            "flops_per_env_step": _scaled(flops, count / steps),
            "bytes_per_env_step": _scaled(nbytes, count / steps),
            "gflops_per_s": None if flops is None else flops / med / 1e9,
            "bytes_per_s": None if nbytes is None else nbytes / med,
        }
        if unrolled or name != "update":
            row.update(check_unrolled(fn, *args))
        if a["missing"]:
            missing[name] = a["missing"]
        if a["notes"]:
            notes[name] = a["notes"]
        rows.append(row)
        log(
            f"{name}: {med * 1e3:.1f} ms, {flops / 1e9 if flops is not None else float('nan'):.3f} GFLOP "
            f"(XLA raw {(a['raw']['flops'] or 0) / 1e9:.3f}), compile {a['compile_s']:.1f} s"
        )
    after = matmul_ceiling(matmul_size, repeats)
    log(f"matmul {matmul_size}^2 float32 (after): {after['gflops_per_s']:.1f} GFLOP/s")
    ceiling = max(before["gflops_per_s"], after["gflops_per_s"])
    for r in rows:
        r["fraction_of_matmul"] = None if r["gflops_per_s"] is None else r["gflops_per_s"] / ceiling
    # what the update is made of: rollout + advantages + its grad steps
    by = {r["part"]: r for r in rows}
    pieces = [(by["rollout"], 1), (by["advantages"], 1), (by["grad step"], by["grad step"]["count"])]
    parts_sum = None
    if all(r["flops"] is not None for r, _ in pieces):
        parts_sum = {k: sum(r[k] * c for r, c in pieces) for k in ("flops", "ms")}
    return {
        "rows": rows,
        "sizes": sizes,
        "loops_corrected": correct,
        "matmul": {"before": before, "after": after, "ceiling_gflops_per_s": ceiling},
        "not_reported": missing,
        "loop_notes": notes,
        "update_vs_parts": parts_sum,
    }


def _fmt(v, scale=1.0):
    return "not reported" if v is None else v * scale


def table(result: dict) -> list[dict]:
    out = []
    for r in result["rows"]:
        out.append(
            {
                "part": r["part"],
                "count": r["count"],
                "gflop_raw": _fmt(r["flops_raw"], 1e-9),
                "gflop": _fmt(r["flops"], 1e-9),
                "gflop_update": _fmt(r["flops_per_update"], 1e-9),
                "kflop_step": _fmt(r["flops_per_env_step"], 1e-3),
                "mb": _fmt(r["bytes"], 1e-6),
                "kb_step": _fmt(r["bytes_per_env_step"], 1e-3),
                "ms": r["ms"],
                "gflops": _fmt(r["gflops_per_s"]),
                "frac": _fmt(r["fraction_of_matmul"], 100.0),
            }
        )
    m = result["matmul"]
    out.append(
        {
            "part": f"matmul {m['after']['size']}^2 (ceiling)",
            "count": "-",
            "gflop_raw": _fmt(m["after"]["flops_xla"], 1e-9),
            "gflop": m["after"]["flops_2n3"] * 1e-9,
            "gflop_update": "-",
            "kflop_step": "-",
            "mb": "-",
            "kb_step": "-",
            "ms": min(m["before"]["s"], m["after"]["s"]) * 1e3,
            "gflops": m["ceiling_gflops_per_s"],
            "frac": 100.0,
        }
    )
    return out


COLUMNS = [
    ("part", "part"),
    ("count", "per update"),
    ("gflop_raw", "GFLOP (XLA raw)"),
    ("gflop", "GFLOP"),
    ("gflop_update", "GFLOP / update"),
    ("kflop_step", "kFLOP / env step"),
    ("mb", "MB accessed"),
    ("kb_step", "kB / env step"),
    ("ms", "ms"),
    ("gflops", "GFLOP/s"),
    ("frac", "% of matmul"),
]


def main(argv=None):
    compile_cold()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", default="navigation", choices=registry.names(), help="the network system")
    ap.add_argument("--n", type=int, default=5, help="team size (and env.max_agents)")
    ap.add_argument("--seeds", type=int, default=1, help="seeds vmapped together, as training runs them")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="2 repeats")
    ap.add_argument("--matmul-size", type=int, default=2048)
    ap.add_argument(
        "--check-unrolled",
        action="store_true",
        help="check the loop correction on the update too (its unrolled HLO is large)",
    )
    ap.add_argument("--out", default=None, help="JSON path (default experiments/results/flops[_<system>].json)")
    args = ap.parse_args(argv)
    repeats = 2 if args.quick else args.repeats
    over = {"system": args.system, "num_agents": args.n, "env.max_agents": args.n}
    config = TrainConfig().replace(**over)
    result = measure(config, args.seeds, repeats, args.matmul_size, args.check_unrolled)
    s = result["sizes"]
    print(
        f"\n{args.system}, N={args.n}, seeds={args.seeds}: {s['env_steps_per_update']:,} env steps and "
        f"{s['grad_steps_per_update']} grad steps (minibatches of {s['minibatch_envs']} episodes) per update; "
        f"median of {repeats}"
    )
    print_table(table(result), COLUMNS)
    ups = result["update_vs_parts"]
    upd = next(r for r in result["rows"] if r["part"] == "update")
    if ups and upd["flops"] is not None:
        print(
            f"\nupdate: {upd['flops'] / 1e9:.2f} GFLOP, {upd['ms']:.0f} ms; rollout + advantages + "
            f"{s['grad_steps_per_update']} x grad step: {ups['flops'] / 1e9:.2f} GFLOP, {ups['ms']:.0f} ms"
        )
    absent = {}
    for name, keys in result["not_reported"].items():
        absent.setdefault(tuple(keys), []).append(name)
    for keys, names in absent.items():
        which = "any part" if len(names) == len(result["rows"]) else ", ".join(names)
        print(f"XLA ({jax.devices()[0].platform}) reported no {', '.join(repr(k) for k in keys)} for {which}")
    for name, notes in result["loop_notes"].items():
        print(f"{name}: {'; '.join(notes)}")
    for r in result["rows"]:
        if r.get("flops_lowered_unrolled"):
            c, u = r["flops_lowered_corrected"], r["flops_lowered_unrolled"]
            print(
                f"loop check, {r['part']} (HLO before optimisation): loops corrected {c / 1e9:.6f} GFLOP, "
                f"scans unrolled {u / 1e9:.6f} ({c / u - 1:+.1e})"
            )
    out = {
        "machine": machine(),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "config": {
            **over,
            "seeds": args.seeds,
            "repeats": repeats,
            "matmul_size": args.matmul_size,
            **{k: getattr(config, k) for k in ("num_envs", "update_epochs", "num_minibatches")},
            "episode_length": config.env.episode_length,
            "graph": config.policy.graph,
        },
        "sizes": s,
        "loops_corrected": result["loops_corrected"],
        "rows": result["rows"],
        "matmul": result["matmul"],
        "update_vs_parts": ups,
        "not_reported": result["not_reported"],
        "loop_notes": result["loop_notes"],
    }
    name = "flops" if args.system == "navigation" else f"flops_{args.system}"
    print(f"wrote {write_json(name, out, args.out)}")


if __name__ == "__main__":
    main()
