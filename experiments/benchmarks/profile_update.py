"""Where one PPO update's time goes: each part jitted and timed alone (median of repeats).

Parts, at the default config (or with any config flag of ``make train``, e.g. ``--num-minibatches 4``):
  rollout         ``num_envs`` whole episodes with the current policy (env + one actor step per t)
  values          the critic on every stored step (GAE's input)
  grad step       one minibatch: loss, gradients of actor and critic, Adam; then the same step's
                  pieces, each forward + backward on the minibatch:
    actor encode    the direction GNN, its MLP and the magnitude GNN on every step at once
    actor recur     the GRU and LRU state updates, scanned over time
    actor heads     the Gaussian mean, the LRU readout and SSM, log pi of the stored actions
    critic          the critic GNN and MLP, Huber loss
    optimizer       clip + Adam on the gradients alone
The update is ``rollout + values + update_epochs * num_minibatches * grad step`` (plus GAE and
bookkeeping); the table shows each part's share. Writes experiments/results/profile_update.json.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import optax

from experiments.benchmarks import compile_cold
from experiments.benchmarks.timing import time_median
from experiments.common import machine, print_table, write_json
from mad_gnn.cli.flags import add_config_flags, config_overrides
from mad_gnn.config import TrainConfig
from mad_gnn.policy import reset_carry
from mad_gnn.ppo import _optimizer, make_trainer


def profile(config: TrainConfig, repeats: int):
    trainer = make_trainer(config)
    policy = trainer.policy
    runner = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    params = runner.params
    n = runner.num_agents
    rollout = jax.jit(lambda p, k: trainer.rollout(p, k, n))
    traj = rollout(params, jax.random.PRNGKey(1))
    mb = jax.tree.map(lambda x: x[:, : config.minibatch_envs], traj)  # (T, MB, ...)
    obs, rec = mb.obs, mb.record
    T = obs.t.shape[0]
    resets = jnp.zeros((T,), bool).at[0].set(True)

    # the pieces of evaluate_sequence, over (T, MB): vmap over MB of (vmap over T | scan over T)
    def encode(p, o):
        return jax.vmap(jax.vmap(lambda x: policy.encode(p, x)))(o)

    def recur(p, enc):
        carry0 = policy.initial_carry((config.minibatch_envs,))

        def body(c, inp):
            e, r = inp
            c = jax.vmap(lambda ci, ei: policy.recur(p, reset_carry(ci, r), ei))(c, e)
            return c, c

        return jax.lax.scan(body, carry0, (enc, resets))[1]

    def heads(p, enc, carries):
        out = jax.vmap(jax.vmap(lambda e, c: policy.heads(p, e, c)))(enc, carries)
        return jax.vmap(jax.vmap(policy.log_prob))(out, rec, obs.agent_mask)

    enc = jax.jit(encode)(params, obs)
    carries = jax.jit(recur)(params, enc)
    total = lambda tree: sum(jnp.sum(jnp.abs(x) if jnp.iscomplexobj(x) else x) for x in jax.tree.leaves(tree))
    grad = lambda f: jax.jit(jax.grad(lambda p, *a: total(f(p, *a)).real))

    values_of = jax.vmap(jax.vmap(policy.value, in_axes=(None, 0)), in_axes=(None, 0))
    critic_loss = lambda p: jnp.mean(optax.huber_loss(values_of(p, obs), 1.0, delta=config.huber_delta))
    tx = _optimizer(config, params)
    opt_state = tx.init(params)
    g = jax.grad(critic_loss)(params)
    adam = jax.jit(lambda g, s, p: optax.apply_updates(p, tx.update(g, s, p)[0]))
    adv = jnp.where(obs.agent_mask, 1.0, 0.0)
    targets = jnp.zeros_like(adv)

    def grad_step(p, s):
        grads, _ = jax.grad(trainer.loss, has_aux=True)(p, (mb, adv, targets), runner.value_norm)
        updates, s = tx.update(grads, s, p)
        return optax.apply_updates(p, updates), s

    step = jax.jit(grad_step)

    parts = [
        ("rollout", rollout, (params, jax.random.PRNGKey(2)), 1),
        ("values", jax.jit(lambda p: values_of(p, traj.obs)), (params,), 1),
        ("grad step", step, (params, opt_state), config.update_epochs * config.num_minibatches),
        ("  actor encode", grad(encode), (params, obs), None),
        ("  actor recur", grad(lambda p, e: recur(p, e)), (params, enc), None),
        ("  actor heads", grad(heads), (params, enc, carries), None),
        ("  critic", jax.jit(jax.grad(critic_loss)), (params,), None),
        ("  optimizer", adam, (g, opt_state, params), None),
    ]
    rows = []
    for name, fn, args, count in parts:
        compile_s, med, runs = time_median(fn, *args, repeats=repeats)
        rows.append({"part": name, "ms": med * 1e3, "count": count, "compile_s": compile_s})
        print(f"{name}: {med * 1e3:.1f} ms", flush=True)
    update_ms = sum(r["ms"] * r["count"] for r in rows if r["count"])
    for r in rows:
        r["share"] = r["ms"] * (r["count"] or 0) / update_ms
        r["ms_per_update"] = r["ms"] * (r["count"] or 0)
    return rows, update_ms


def main(argv=None):
    compile_cold()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--graph", nargs="+", default=["scene", "ego"], choices=["scene", "ego"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=None)
    add_config_flags(ap)
    args = ap.parse_args(argv)
    out = {"machine": machine(), "N": args.n, "modes": {}}
    for graph in args.graph:
        over = {"num_agents": args.n, "env.max_agents": args.n, "policy.graph": graph, **config_overrides(args)}
        config = TrainConfig().replace(**over)
        rows, update_ms = profile(config, args.repeats)
        print(f"\ngraph={graph}, N={args.n}: sum of the parts {update_ms / 1e3:.2f} s per update")
        print_table(
            rows,
            [
                ("part", "part"),
                ("ms", "ms each"),
                ("count", "per update"),
                ("ms_per_update", "ms / update"),
                ("share", "share"),
            ],
        )
        out["modes"][graph] = {"rows": rows, "update_ms": update_ms, "overrides": over}
    print(f"wrote {write_json('profile_update', out, args.out)}")


if __name__ == "__main__":
    main()
