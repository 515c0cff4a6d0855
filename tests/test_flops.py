"""experiments/benchmarks/flops.py: XLA's cost analysis, with loops counted by their trip counts,
on small programs whose FLOPs are known."""

import jax
import jax.numpy as jnp
import pytest

from experiments.benchmarks.flops import analyse, check_unrolled, xla_cost, xla_counts_trip_counts


def test_matmul_cost_is_2mnk():
    m, k, n = 64, 48, 32
    a, b = jnp.ones((m, k), jnp.float32), jnp.ones((k, n), jnp.float32)
    assert xla_cost(jax.jit(jnp.matmul).lower(a, b).compile())["flops"] == 2 * m * n * k
    assert analyse(jnp.matmul, a, b)["cost"]["flops"] == 2 * m * n * k


def test_a_scan_counts_every_step():
    size, length = 32, 10
    x = jnp.ones((size, size), jnp.float32) / size
    loop = lambda x: jax.lax.scan(lambda c, _: (c @ x, None), x, None, length=length)[0]
    step = 2 * size**3
    assert analyse(loop, x)["cost"]["flops"] == pytest.approx(length * step, rel=1e-3)
    if not xla_counts_trip_counts():  # what the correction is for: XLA counts the body once
        assert xla_cost(jax.jit(loop).lower(x).compile())["flops"] < 2 * step


def _toy_update(epochs, minibatches, dim=16, rows=8, steps=5):
    """An update of ``epochs x minibatches`` gradient steps of a small recurrent model (a scan over
    ``steps`` inside each step): nested scans, as in trainer.update."""

    def loss(w, xs):
        h = jax.lax.scan(lambda h, x: (jnp.tanh(h @ w + x), None), jnp.zeros((rows, dim)), xs)[0]
        return jnp.sum(h**2)

    def grad_step(w, xs):
        return w - 1e-2 * jax.grad(loss)(w, xs)

    def update(w, data):  # data: (epochs, minibatches, steps, rows, dim)
        def epoch(w, batches):
            return jax.lax.scan(lambda w, xs: (grad_step(w, xs), None), w, batches)[0], None

        return jax.lax.scan(epoch, w, data)[0]

    w = jnp.eye(dim, dtype=jnp.float32) * 0.5
    data = jnp.ones((epochs, minibatches, steps, rows, dim), jnp.float32) * 0.1
    return grad_step, update, w, data


def test_update_costs_at_least_its_gradient_steps():
    epochs, minibatches = 3, 4
    grad_step, update, w, data = _toy_update(epochs, minibatches)
    step = analyse(grad_step, w, data[0, 0])["cost"]
    whole = analyse(update, w, data)["cost"]
    n = epochs * minibatches
    assert whole["flops"] >= n * step["flops"] * (1 - 1e-3)
    assert whole["flops"] == pytest.approx(n * step["flops"], rel=0.02)  # nothing else in the toy update
    assert whole["bytes accessed"] >= n * step["bytes accessed"] * 0.5


def test_loop_correction_matches_the_unrolled_program():
    grad_step, update, w, data = _toy_update(2, 3)
    for fn, args in ((grad_step, (w, data[0, 0])), (update, (w, data))):
        check = check_unrolled(fn, *args)
        assert check["flops_lowered_corrected"] == pytest.approx(
            check["flops_lowered_unrolled"], rel=1e-3
        )  # loop counters
