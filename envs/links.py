"""Communication faults: the randomness of the links a system's communication graph loses.

A link ``j -> i`` of G_c is down at a step with probability ``link_drop_prob`` (with
``symmetric``, the pair ``i <-> j`` shares one draw). The draws come from ``link_key`` of the key
``reset``/``step`` receive, a stream of its own, so the functions stay pure and everything else
(placements, grids, disturbances) is drawn from that key exactly as without faults. Faults act
on the graph the policy sees (``GraphObs.adj``), never on the physics: the paper's support
matrix ``S_c`` changes (Theorem 2's ``Delta S``), the plant does not. Navigation and the power
grid share this stream; they differ only in how the ``(n, n)`` uniform draws are laid out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.system import is_concrete

# ``fold_in`` salt of the link-drop stream. A large constant: ``split(key, n)`` hashes small
# counters, so ``fold_in(key, 3)`` would share a word with ``split(key, 3)[0]``.
LINK_SALT = 0x4C494E4B  # "LINK"


def link_key(key: jax.Array) -> jax.Array:
    """The key of the dropped links, derived from the key of ``reset``/``step``."""
    return jax.random.fold_in(key, LINK_SALT)


def may_drop(prob) -> bool:
    """False only for a concrete ``prob`` of 0 (nothing is drawn then); a traced probability (a
    sweep) may be > 0."""
    return not is_concrete(prob) or float(np.max(np.asarray(prob))) > 0


def graph_key(key, prob):
    """The key ``observe`` draws the dropped links from: ``link_key(key)``, or None when no link
    can drop (or no key is given)."""
    return link_key(key) if key is not None and may_drop(prob) else None


def uniform_pairs(key: jax.Array, n: int) -> jax.Array:
    """``(n, n)`` uniform [0, 1) draws in one block (navigation's layout)."""
    return jax.random.uniform(key, (n, n))


def symmetrize(u: jax.Array) -> jax.Array:
    """``u`` with its strict upper triangle mirrored below: the pair ``i <-> j`` shares a value."""
    n = u.shape[0]
    return jnp.where(jnp.triu(jnp.ones((n, n), bool), 1), u, u.T)


def dropped_links(key: jax.Array, n: int, prob, symmetric=True, uniform=uniform_pairs) -> jax.Array:
    """``(n, n)`` bool, true where the link ``j -> i`` is down: each link independently with
    probability ``prob``; with ``symmetric`` the pair ``i <-> j`` shares one draw. ``prob``
    and ``symmetric`` may be traced (a sweep over them is one program); ``prob = 1`` drops
    every link. ``uniform(key, n)`` lays out the draws (``uniform_pairs`` by default)."""
    u = uniform(key, n)  # in [0, 1): u < 0 never, u < 1 always
    u = jnp.where(symmetric, symmetrize(u), u)
    return u < prob


def drop_links(adj: jax.Array, key, prob, symmetric=True, uniform=uniform_pairs) -> jax.Array:
    """``adj`` minus the links dropped this step (``dropped_links``). A concrete ``prob`` of 0
    draws nothing, so the graph is bit for bit the fault-free one; otherwise ``key`` (the
    ``graph_key`` of the reset/step key) is required."""
    if not may_drop(prob):
        return adj
    if key is None:
        raise ValueError("a key is needed to drop links (link_drop_prob > 0): pass the key of reset/step")
    return adj & ~dropped_links(key, adj.shape[0], prob, symmetric, uniform)
