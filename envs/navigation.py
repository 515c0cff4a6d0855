"""The InforMARL navigation scenario: a ``NetworkSystem`` (``envs.system``) in pure JAX.

N agents (point masses) move to their own goals among static obstacles. The network system of
the paper (eq. 1, ``x_t = f(x_{t-1}, u_{t-1}) + w_t``) is written here in *error coordinates*
``e_i = [p_i - g_i, v_i]``; the disturbance ``w_t`` is injected after the physics step.

Padding. Static shapes come from ``EnvParams.max_agents`` and ``EnvParams.num_obstacles``; the
number of active agents is *data* (``EnvState.num_agents``), so one compiled program serves
every team size up to ``max_agents`` under ``vmap``. Entities are ordered
``[agents (A), goals (A), obstacles (M)]``, E = 2A + M. Padded agents and their goals are inert:
they never move, collide, earn reward or appear in any graph.

Graph form (``envs.system.GraphObs``). The GNNs of ``mad_gnn`` consume the *dense* form: an
``(E, E)`` boolean adjacency and the ``(E, E, 1)`` edge distances, stored once per environment
(they do not depend on the ego agent), with the entity features ``nodes (E, 6) = [v, p, g]``
(a landmark's "goal" is its own position) and their types. A message ``j -> i`` reads
``nodes[j] - frame[i]`` with ``frame = [v_i, p_i, p_i]``: the sender in the receiver's frame,
``[v_j - v_i, p_j - p_i, g_j - p_i]``; for an agent receiver exactly its ego graph
(``GraphObs.ego_nodes``, the reference's ``node_obs``). The policy's graph networks run dense
masked attention over these nodes (``mad_gnn.gnn``).

Large networks (``EnvParams.neighbour_capacity = K > 0``): nothing of the step costs ``E^2``. The
graph is given as neighbour lists only (``GraphObs.neighbours``, K nearest within ``comm_radius``,
found by a cell list, ``envs.neighbours``; ``adj`` and ``edges`` are ``None``), and the contact
forces, collisions and obstacle hits read the colliders in the cells around each agent (cells of
side ``contact_reach``, at most ``CONTACT_RUN_CAPACITY`` colliders read per row of three cells). A collider
farther than the reach is left out of the force; its term is below ``1e-17 contact_force
contact_margin``, under float32's resolution of any force that matters. What the lists or the
cells could not hold is counted (``graph_overflow``, ``contact_overflow``), never dropped in
silence. With dropped links, or constants that are not numbers (a vmapped sweep over them), the
dense computations run as without lists and the lists are read off the dense graph.

API (gymnax order, observation first): ``obs, state = reset(key, params, num_agents)``,
``obs, state, rewards, done, info = step(key, state, action, params)``; ``Navigation()`` is the
same as a ``NetworkSystem`` object.

Order of operations in ``step`` (matching the original numpy implementation):
  1. force = sensitivity * u + contact forces (softplus penetration between colliding entities);
  2. v <- v (1 - damping) + force / mass * dt;  speed clipped to ``max_speed``;  p <- p + v dt;
  3. the disturbance ``w_t = std * N(0, I) * exp(-decay * t)`` is added to [p, v];
  4. rewards, collisions and observations are computed on the new state.

Wind (``EnvParams.wind_force``, ``wind_fraction``, ``wind_start``): a sustained disturbance, a
constant force ``F_i = wind_force * d`` on a share ``wind_fraction`` of the agents, all along one
direction ``d`` (a uniform angle), from step ``wind_start`` on. Which agents and the direction are
drawn at reset from a stream of their own (``wind_key``), kept in ``EnvState.wind`` (0 without
wind). The plant feels the push (a force beside the contact forces in step 1 above); the nominal
model does not know it, so the reconstructed disturbance carries a constant residual
(``F_i dt^2 / m`` in p and ``F_i dt / m`` in v while no speed is clipped). The proportional base
controller then settles at the plant's equilibrium ``p* = g + F_i / sensitivity, v* = 0`` (``wind_equilibrium``),
not at the goal: ``Navigation.error_state`` is measured about it (as the power grid's is about the
plant's equilibrium after line trips), ``deviation`` (the coordinates of w) stays about the goal,
the nominal equilibrium, and the reward is still about reaching the goal. With a concrete
``wind_force`` of 0 nothing of it is computed: every episode is bit for bit the one without the
wind fields.

Integral action (``EnvParams.base_integral_gain = k_i > 0``): the base controller becomes
``u_base = (g - p) + k_i z``, with ``z`` (``EnvState.integral``, (A, 2)) the integral of the goal
error, updated in every step from the state *before* it (forward Euler, as the physics):
``z_t = z_{t-1} + (g - p_{t-1}) dt``, ``z_0 = 0``, zero in padded slots. It is the controller's own
state, known exactly: the plant and the nominal model (``Navigation.nominal_model``) update it
identically, so it carries no disturbance and ``deviation`` (``[p - g, v]``) is unchanged. Under a
constant push the plant's equilibrium under the base controller is then the goal itself
(``v* = 0``, ``p* = g``, ``z* = -F_i / (k_i sensitivity)``): the error state is ``[p - g, v]`` again,
with or without wind. With a concrete ``base_integral_gain`` of 0 nothing of it is computed (``z``
stays 0): every episode is bit for bit the one without the field. ``k_i = 0.5`` is the recommended
value (measured: the nominal plant's error halves well within ``check_conformance``'s horizon, and
the base controller alone settles at the goals under ``wind_force = 0.5`` within 100 steps).

Communication faults (``EnvParams.comm_radius``, ``link_drop_prob``) act on the graph the policy
sees (``GraphObs.adj``), never on the physics: the paper's support matrix ``S_c`` changes
(Theorem 2's ``Delta S``), the plant does not. Dropped links are drawn from a key derived from
the key ``reset``/``step`` receive (``link_key``, ``envs.links``), so the functions stay pure.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# dropped_links and link_key: also this module's API (nav.dropped_links)
from envs.links import drop_links, dropped_links, graph_key, link_key  # noqa: F401
from envs.neighbours import cell_candidates, from_adjacency, radius_neighbours
from envs.system import (
    GraphObs,
    Neighbours,
    NetworkSystem,
    SystemSpec,
    check_field,
    check_num_agents,
    need,
    safe_sqrt,
)
from envs.system import is_concrete as _is_concrete

AGENT, GOAL, OBSTACLE = 0, 1, 2
NUM_TYPES = 3
ACTION_DIM = 2  # a force direction in the plane
OBS_DIM = 6  # [v, p, g - p]
NODE_DIM = 6  # [v, p, g] of every entity (its type is GraphObs.node_type)
EDGE_DIM = 1  # the distance
DISTURBANCE_DIM = 4  # [p - g, v]
# the contact cells' reach beyond the largest contact distance, in contact margins: a softplus
# penetration force at that depth is e^-40 of the margin's, and the colliders read per row of three
# cells (disks that do not overlap fill at most 10 of them)
CONTACT_REACH_MARGINS = 40.0
CONTACT_RUN_CAPACITY = 16


def _static(default):
    return struct.field(pytree_node=False, default=default)


@struct.dataclass
class EnvParams:
    """Every constant of the scenario; reference values are the defaults.

    A pytree: the sizes (``max_agents``, ``num_obstacles``, ``episode_length``,
    ``placement_candidates``, ``link_drop_symmetric``) are static, the physical constants are
    leaves, so a sweep over, e.g., ``nominal_mass`` is a ``vmap`` over a stacked ``EnvParams``. With
    Python numbers it is also hashable (a static jit argument). ``nominal_*`` fields set
    the *model* that the disturbance observer uses (paper, Theorem 1: ``w_t = x_t - f(x_{t-1},
    u_{t-1})``); ``None`` means "same as the simulated physics". Setting them apart from
    ``mass``/``damping``/``sensitivity`` simulates model mismatch.

    The communication graph (``GraphObs.adj``, the paper's ``G_c``) links two active entities
    closer than ``comm_radius`` (``edge_radius`` in run directories saved before the rename;
    ``mad_gnn.checkpoint.read_config`` maps it). With ``link_drop_prob = p > 0`` every link is
    dropped independently with probability p at every step (both directions together when
    ``link_drop_symmetric``, else each direction on its own). Both options can differ between
    training and evaluation: the policy's parameters do not depend on the graph.

    Wind (the module's docstring): ``wind_force`` is the push's magnitude, a force in the units of
    ``sensitivity * u`` and of the contact forces (an acceleration ``wind_force / mass``);
    ``wind_fraction`` the share of the active agents it pushes (``floor(wind_fraction * n + 1/2)``
    of them, drawn at reset); ``wind_start`` the step from which it blows: the transition out of a
    state at ``t >= wind_start`` feels it (0: from the first step). All three are leaves (a sweep
    over them is a ``vmap``) and may differ between training and evaluation.

    ``base_integral_gain`` (``k_i >= 0``, a leaf): integral action in the base controller,
    ``u_base = (g - p) + k_i z`` (the module's docstring); 0 (the default) is the proportional
    controller of the paper, bit for bit.
    """

    max_agents: int = _static(5)
    num_obstacles: int = _static(3)
    world_size: float = 1.0  # world is [-world_size, world_size]^2
    spawn_fraction: float = 0.8  # goals and obstacles are drawn in this fraction of the world
    agent_radius: float = 0.05
    goal_radius: float = 0.05
    obstacle_radius: float = 0.05
    mass: float = 1.0
    dt: float = 0.1
    damping: float = 0.25
    sensitivity: float = 5.0  # force = sensitivity * u
    max_speed: float = 2.0
    contact_force: float = 100.0
    contact_margin: float = 1e-3
    goal_threshold: float = 0.05  # "inside the goal" when ||p - g|| < goal_threshold
    goal_reward: float = 5.0
    collision_penalty: float = 5.0
    episode_length: int = _static(25)
    comm_radius: float = 1.0  # communication radius of G_c
    link_drop_prob: float = 0.0  # probability that a link is down at a step
    link_drop_symmetric: bool = _static(True)  # a dropped link is dropped in both directions
    disturbance_std: float = 0.1
    disturbance_decay: float = 0.1
    placement_candidates: int = _static(64)  # bounded rejection sampling at reset
    nominal_mass: float | None = None
    nominal_damping: float | None = None
    nominal_sensitivity: float | None = None
    wind_force: float = 0.0  # the push's magnitude (a force, as sensitivity * u); 0: no wind
    wind_fraction: float = 1.0  # the share of the active agents it pushes
    wind_start: int = 0  # the step from which it blows
    base_integral_gain: float = 0.0  # k_i of the base controller's integral action; 0: proportional only
    # > 0: the observation also carries G_c as neighbour lists of this many entries per entity
    # (GraphObs.neighbours, found by a cell list, envs.neighbours), on which the policy's graph
    # networks do E K work instead of E^2; an entity with more neighbours keeps the nearest,
    # and the rest is counted in the ``graph_overflow`` metric (mad_gnn.rollout.graph_overflow)
    neighbour_capacity: int = _static(0)
    neighbour_row_capacity: int = _static(32)  # entities the cell list reads per row of three cells
    # > 0: each goal is drawn within this box half-width of its agent's start (clipped into the
    # world), so that the task stays the same trip in a larger world; 0: anywhere (the paper's)
    goal_spread: float = 0.0

    def __post_init__(self):
        for name in (
            "max_agents",
            "num_obstacles",
            "episode_length",
            "placement_candidates",
            "neighbour_row_capacity",
        ):
            need(
                self,
                isinstance(getattr(self, name), (int, np.integer)) and not isinstance(getattr(self, name), bool),
                name,
                "must be an int",
            )
        need(self, self.max_agents >= 1, "max_agents", "must be >= 1")
        need(self, self.num_obstacles >= 0, "num_obstacles", "must be >= 0")
        need(self, self.episode_length >= 1, "episode_length", "must be >= 1")
        need(
            self,
            isinstance(self.neighbour_capacity, (int, np.integer)) and self.neighbour_capacity >= 0,
            "neighbour_capacity",
            "must be an int >= 0 (0: no neighbour lists)",
        )
        need(self, self.neighbour_row_capacity >= 1, "neighbour_row_capacity", "must be >= 1")
        need(self, self.placement_candidates >= 1, "placement_candidates", "must be >= 1")
        need(self, isinstance(self.link_drop_symmetric, (bool, np.bool_)), "link_drop_symmetric", "must be a bool")
        # the leaves are checked where they are concrete (a vmapped sweep checks its values when made)
        positive = (
            "world_size",
            "agent_radius",
            "goal_radius",
            "obstacle_radius",
            "mass",
            "dt",
            "max_speed",
            "contact_margin",
            "comm_radius",
        )
        for name in positive:
            check_field(self, name, lambda v: _numbers(v) and np.all(v > 0), "must be a finite number > 0")
        nonneg = (
            "damping",
            "sensitivity",
            "contact_force",
            "goal_threshold",
            "disturbance_std",
            "disturbance_decay",
            "goal_reward",
            "collision_penalty",
            "base_integral_gain",
            "goal_spread",
        )
        for name in nonneg:
            check_field(self, name, lambda v: _numbers(v) and np.all(v >= 0), "must be a finite number >= 0")
        check_field(self, "damping", lambda v: np.all(np.asarray(v) <= 1), "must be in [0, 1]")
        check_field(self, "spawn_fraction", lambda v: _numbers(v) and np.all((0 < v) & (v <= 1)), "must be in (0, 1]")
        check_field(
            self, "link_drop_prob", lambda v: _numbers(v) and np.all((0 <= v) & (v <= 1)), "must be a number in [0, 1]"
        )
        for name in ("nominal_mass", "nominal_damping", "nominal_sensitivity"):
            check_field(
                self,
                name,
                lambda v, name=name: _numbers(v) and np.all(v >= 0) and (name != "nominal_mass" or np.all(v > 0)),
                "must be None or a finite number >= 0 (> 0 for mass)",
            )
        check_field(self, "wind_force", lambda v: _numbers(v) and np.all(v >= 0), "must be a finite number >= 0")
        check_field(
            self, "wind_fraction", lambda v: _numbers(v) and np.all((0 <= v) & (v <= 1)), "must be a number in [0, 1]"
        )
        check_field(
            self,
            "wind_start",
            lambda v: np.asarray(v).dtype.kind in "iu" and not isinstance(v, (bool, np.bool_)) and np.all(v >= 0),
            "must be an int >= 0",
        )
        if _is_concrete(self.wind_force) and _is_concrete(self.sensitivity):
            need(
                self,
                not np.any((np.asarray(self.wind_force) > 0) & (np.asarray(self.sensitivity) == 0)),
                "wind_force",
                "needs sensitivity > 0 (the base controller has no equilibrium to settle at otherwise)",
            )

    @property
    def num_entities(self) -> int:
        return 2 * self.max_agents + self.num_obstacles

    @property
    def nominal(self) -> "EnvParams":
        """The model that the disturbance observer believes in."""
        return dataclasses.replace(
            self,
            mass=self.mass if self.nominal_mass is None else self.nominal_mass,
            damping=self.damping if self.nominal_damping is None else self.nominal_damping,
            sensitivity=self.sensitivity if self.nominal_sensitivity is None else self.nominal_sensitivity,
            nominal_mass=None,
            nominal_damping=None,
            nominal_sensitivity=None,
            wind_force=0.0,  # the model does not know the wind
        )

    @property
    def has_model_mismatch(self) -> bool:
        """Static: whether ``step`` reconstructs the disturbance with a model of its own. A ``None``
        nominal field is the plant's value; a traced one (a sweep) always counts as a mismatch."""
        n = self.nominal
        pairs = ((n.mass, self.mass), (n.damping, self.damping), (n.sensitivity, self.sensitivity))
        if not all(_is_concrete(a) and _is_concrete(b) for a, b in pairs):
            return True
        return any(bool(np.any(np.asarray(a) != np.asarray(b))) for a, b in pairs)

    @property
    def has_wind(self) -> bool:
        """Static: whether the plant may feel a push. False only for a concrete ``wind_force`` of 0
        (then nothing of the wind is computed); a traced one (a sweep) always counts."""
        return not _is_concrete(self.wind_force) or bool(np.any(np.asarray(self.wind_force) != 0))

    @property
    def has_integral(self) -> bool:
        """Static: whether the base controller has integral action. False only for a concrete
        ``base_integral_gain`` of 0 (then the integrator is never computed); a traced one counts."""
        k = self.base_integral_gain
        return not _is_concrete(k) or bool(np.any(np.asarray(k) != 0))


def _numbers(v) -> bool:
    """A real number (or array of them), finite: not a bool, a string or None."""
    a = np.asarray(v)
    return a.dtype.kind in "iuf" and not isinstance(v, (bool, np.bool_)) and bool(np.all(np.isfinite(a)))


@struct.dataclass
class EnvState:
    agent_pos: jax.Array  # (A, 2)
    agent_vel: jax.Array  # (A, 2)
    goal_pos: jax.Array  # (A, 2)
    obstacle_pos: jax.Array  # (M, 2)
    num_agents: jax.Array  # () int32, active agents are slots [0, num_agents)
    t: jax.Array  # () int32, steps taken in this episode
    disturbance: jax.Array  # (A, 4) latest observed w_t in error coordinates [dp, dv]
    # (A, 2) the wind's unit direction on the agents it pushes, 0 on the others; drawn at reset only
    # where params.has_wind (0 everywhere otherwise: a state reset without wind is never pushed)
    wind: jax.Array
    # (A, 2) the base controller's integrator z (params.base_integral_gain): 0 at reset and in padded
    # slots, and always 0 where the gain is a concrete 0 (never updated then)
    integral: jax.Array

    @property
    def agent_mask(self) -> jax.Array:
        return jnp.arange(self.agent_pos.shape[-2]) < self.num_agents[..., None]


@struct.dataclass
class StepInfo:
    goal_reached: jax.Array  # (A,) bool, ||p - g|| < goal_threshold
    agent_collisions: jax.Array  # (A,) int32, number of other agents in contact
    obstacle_collisions: jax.Array  # (A,) bool, touching any obstacle
    nonfinite_action: jax.Array  # (A,) bool, the action had a NaN/inf and was replaced by 0
    # (A,) int32 colliders left unread by the contact cells (EnvParams.neighbour_capacity > 0), the
    # more of the forces' (before the step) and the collisions' (after it); None where contacts are
    # dense pairwise
    contact_overflow: jax.Array | None = None


# --------------------------------------------------------------------------------------------
# helpers


def _float_dtype():
    return jnp.zeros(()).dtype  # float32, or float64 under jax_enable_x64


def _safe_norm(x: jax.Array) -> jax.Array:
    """||x|| over a trailing axis of size 2, written by components, which XLA:CPU vectorises better
    than a reduction over a size-2 minor axis (docs/design_choices.md, "Implementation choices
    measured for speed")."""
    return safe_sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1])


def _pairwise(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Pairwise ``a_i - b_j`` by components and its norm: (dx, dy, dist), each (len(a), len(b))."""
    dx = a[:, 0][:, None] - b[:, 0][None, :]
    dy = a[:, 1][:, None] - b[:, 1][None, :]
    return dx, dy, safe_sqrt(dx * dx + dy * dy)


# --------------------------------------------------------------------------------------------
# reset


def _place(
    key, count, half_width, radius, fixed_pos, fixed_radius, fixed_mask, active, num_candidates, around=None, cells=None
):
    """Place ``count`` disks sequentially, each clear of ``fixed`` disks and of earlier ones.

    Bounded rejection sampling: each disk draws ``num_candidates`` uniform candidates and keeps
    the first one that overlaps nothing; if none does (vanishingly rare at the densities used
    here), the candidate with the largest clearance. Inactive slots are parked at 0 and ignored.
    ``around = (centers (count, 2), spread, bound)``: disk i's candidates are uniform within
    ``spread`` of ``centers[i]``, clipped into ``[-bound, bound]^2``.

    ``cells = (world, reach)`` (static numbers): the same placement, with each candidate checked
    against the disks in the 9 cells of side ``reach`` around it only (``_place_in_cells``), where
    ``reach`` is at least the largest overlap distance: ``O(count)`` work instead of ``O(count^2)``.
    """
    dtype = fixed_pos.dtype
    cands = jax.random.uniform(key, (count, num_candidates, 2), dtype, -half_width, half_width)
    if around is not None:  # a spread of 0 (a sweep's traced value) keeps the uniform candidates
        centers, spread, bound = around
        box = jax.random.uniform(key, (count, num_candidates, 2), dtype, -1.0, 1.0) * spread
        cands = jnp.where(spread > 0, jnp.clip(centers[:, None, :] + box, -bound, bound), cands)
    if cells is not None:
        return _place_in_cells(cands, radius, fixed_pos, fixed_radius, fixed_mask, active, *cells)

    def body(placed, i):
        pos, mask = placed
        others = jnp.concatenate([fixed_pos, pos])
        others_r = jnp.concatenate([fixed_radius, jnp.full((count,), radius, dtype)])
        others_m = jnp.concatenate([fixed_mask, mask])
        d = _safe_norm(cands[i][:, None, :] - others[None])  # (K, F + count)
        clearance = jnp.where(others_m[None], d - (radius + others_r)[None], jnp.inf).min(axis=1)
        return _choose(placed, i, cands[i], clearance, active), None

    init = (jnp.zeros((count, 2), dtype), jnp.zeros((count,), bool))
    (pos, _), _ = jax.lax.scan(body, init, jnp.arange(count))
    return pos


def _choose(placed, i, cands, clearance, active):
    """Disk i at its first candidate clear of every disk, else at the one of largest clearance."""
    pos, mask = placed
    ok = clearance >= 0
    choice = jnp.where(ok.any(), jnp.argmax(ok), jnp.argmax(clearance))
    p = jnp.where(active[i], cands[choice], 0.0)
    return pos.at[i].set(p), mask.at[i].set(active[i])


# disks recorded per placement cell; a cell of the largest overlap distance holds at most 4 disks
# that do not overlap (the fixed obstacles, drawn uniformly, may)
PLACEMENT_CELL_CAPACITY = 8
PLACEMENT_CHUNK = 8  # candidates checked at a time


def _place_in_cells(cands, radius, fixed_pos, fixed_radius, fixed_mask, active, world, reach):
    """``_place`` with the disks kept in a cell table (cells of side >= ``reach`` on a square of side
    ``world`` centred at 0; points outside fall into the border cells): each candidate reads the 9
    cells around it, and reads its candidates ``PLACEMENT_CHUNK`` at a time until one is clear. A
    disk farther than ``reach`` cannot overlap, so every choice is the dense one's, bit for bit,
    while no cell holds more than ``PLACEMENT_CELL_CAPACITY`` disks."""
    count, dtype = cands.shape[0], fixed_pos.dtype
    f = fixed_pos.shape[0]
    side = max(1, int(world // reach))
    size = world / side
    empty = side * side  # a row of no disks, read for cells outside the world
    cap = PLACEMENT_CELL_CAPACITY

    def cell_ij(p):
        return jnp.clip(jnp.floor((p + 0.5 * world) / size).astype(jnp.int32), 0, side - 1)

    fij = cell_ij(fixed_pos)
    fid = jnp.where(fixed_mask, fij[:, 0] * side + fij[:, 1], empty)
    order = jnp.argsort(fid)
    sid = fid[order]
    rank = jnp.arange(f) - jnp.searchsorted(sid, sid, side="left")  # place within its cell
    table = jnp.full((empty + 1, cap), -1, jnp.int32)
    table = table.at[sid, jnp.where((rank < cap) & (sid < empty), rank, cap)].set(order.astype(jnp.int32), mode="drop")
    filled = jnp.zeros((empty + 1,), jnp.int32).at[fid].add(1)
    all_pos = jnp.concatenate([fixed_pos, jnp.zeros((count, 2), dtype)])
    all_r = jnp.concatenate([fixed_radius, jnp.full((count,), radius, dtype)])
    offsets = jnp.asarray([(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)], jnp.int32)

    k = cands.shape[1]
    chunk = min(PLACEMENT_CHUNK, k)
    chunks = -(-k // chunk)
    padded = jnp.pad(cands, ((0, 0), (0, chunks * chunk - k), (0, 0)))

    def clearance(c, table, all_pos):
        nij = cell_ij(c)[:, None, :] + offsets[None]  # (chunk, 9, 2)
        inside = jnp.all((nij >= 0) & (nij < side), axis=-1)
        ids = table[jnp.where(inside, nij[..., 0] * side + nij[..., 1], empty)]  # (chunk, 9, cap)
        d = _safe_norm(c[:, None, None, :] - all_pos[jnp.maximum(ids, 0)])
        return jnp.where(ids >= 0, d - (radius + all_r[jnp.maximum(ids, 0)]), jnp.inf).min(axis=(1, 2))

    def first_clear(i, table, all_pos):
        """The index of disk i's first candidate clear of every disk, else of its largest clearance:
        the candidates read ``chunk`` at a time, until one is clear (the first chunk, nearly always)."""

        def more(c):
            j, found, _, _ = c
            return (j < chunks) & ~found

        def read(c):
            j, _, best, best_gap = c
            gap = clearance(jax.lax.dynamic_slice_in_dim(padded[i], j * chunk, chunk), table, all_pos)
            gap = jnp.where(j * chunk + jnp.arange(chunk) < k, gap, -jnp.inf)  # padding is never chosen
            ok = gap >= 0
            top = jnp.argmax(gap)
            better = gap[top] > best_gap  # the first of equal clearances, as argmax over all of them
            pick = jnp.where(ok.any(), jnp.argmax(ok), top) + j * chunk
            return j + 1, ok.any(), jnp.where(ok.any() | better, pick, best), jnp.maximum(best_gap, gap[top])

        init = (jnp.int32(0), jnp.bool_(False), jnp.int32(0), jnp.asarray(-jnp.inf, dtype))
        return jax.lax.while_loop(more, read, init)[2]

    def body(carry, i):
        placed, all_pos, table, filled = carry
        pos, mask = placed
        p = jnp.where(active[i], cands[i, first_clear(i, table, all_pos)], 0.0)
        placed = (pos.at[i].set(p), mask.at[i].set(active[i]))
        pij = cell_ij(p)
        pid = jnp.where(active[i], pij[0] * side + pij[1], empty)
        keep = (filled[pid] < cap) & (pid < empty)  # a full cell (or an inactive disk) records nothing
        slot = jnp.minimum(filled[pid], cap - 1)
        entry = jnp.where(keep, f + i, table[pid, slot]).astype(jnp.int32)
        table = jax.lax.dynamic_update_slice(table, entry[None, None], (pid, slot))
        return (placed, all_pos.at[f + i].set(p), table, filled.at[pid].add(1)), None

    init = ((jnp.zeros((count, 2), dtype), jnp.zeros((count,), bool)), all_pos, table, filled)
    ((pos, _), *_), _ = jax.lax.scan(body, init, jnp.arange(count))
    return pos


def reset(key: jax.Array, params: EnvParams, num_agents) -> tuple[GraphObs, EnvState]:
    """Sample an episode start as the reference does.

    1. obstacles uniform in ``spawn_fraction`` of the world;
    2. agents uniform in the world, not overlapping obstacles or each other;
    3. goals uniform in ``spawn_fraction`` of the world, not overlapping obstacles or each other
       (with ``goal_spread > 0``: within ``goal_spread`` of their agent's start, see
       ``constant_density``).
    """
    n = check_num_agents(num_agents, params.max_agents)
    A, M, dtype = params.max_agents, params.num_obstacles, _float_dtype()
    k_obs, k_agent, k_goal = jax.random.split(key, 3)
    inner = params.world_size * params.spawn_fraction
    obstacle_pos = jax.random.uniform(k_obs, (M, 2), dtype, -inner, inner)
    obs_r = jnp.full((M,), params.obstacle_radius, dtype)
    obs_m = jnp.ones((M,), bool)
    active = jnp.arange(A) < n
    agent_cells = goal_cells = None
    if contact_cells(params) and _is_concrete(params.goal_radius) and np.ndim(params.goal_radius) == 0:
        world = 2.0 * float(params.world_size) + 1.0  # the candidates' square, with a margin
        r_obs = float(params.obstacle_radius)
        agent_cells = (world, float(params.agent_radius) + max(float(params.agent_radius), r_obs))
        goal_cells = (world, float(params.goal_radius) + max(float(params.goal_radius), r_obs))
    agent_pos = _place(
        k_agent,
        A,
        params.world_size,
        params.agent_radius,
        obstacle_pos,
        obs_r,
        obs_m,
        active,
        params.placement_candidates,
        cells=agent_cells,
    )
    spread = params.goal_spread
    around = None if _is_concrete(spread) and float(spread) == 0 else (agent_pos, spread, inner)
    goal_pos = _place(
        k_goal,
        A,
        inner,
        params.goal_radius,
        obstacle_pos,
        obs_r,
        obs_m,
        active,
        params.placement_candidates,
        around,
        cells=goal_cells,
    )
    return _initial_state(params, agent_pos, goal_pos, obstacle_pos, n, key)


# ``fold_in`` salt of the wind's stream (a large constant, as ``envs.links.LINK_SALT``)
WIND_SALT = 0x57494E44  # "WIND"


def wind_key(key: jax.Array) -> jax.Array:
    """The key the wind is drawn from at reset, derived from the reset key: the placements and the
    dropped links are drawn exactly as without wind."""
    return jax.random.fold_in(key, WIND_SALT)


def draw_wind(key: jax.Array, params: EnvParams, n) -> jax.Array:
    """``(A, 2)``: one direction ``(cos a, sin a)``, ``a`` uniform in [0, 2 pi), on
    ``floor(wind_fraction * n + 1/2)`` of the ``n`` active agents drawn uniformly, 0 elsewhere."""
    A, dtype = params.max_agents, _float_dtype()
    k_dir, k_who = jax.random.split(key)
    angle = jax.random.uniform(k_dir, (), dtype, 0.0, 2 * jnp.pi)
    active = jnp.arange(A) < n
    order = jnp.argsort(jnp.where(active, jax.random.uniform(k_who, (A,), dtype), 2.0))
    rank = jnp.zeros((A,), jnp.int32).at[order].set(jnp.arange(A, dtype=jnp.int32))  # a random order of the active
    count = jnp.floor(jnp.asarray(params.wind_fraction, dtype) * n + 0.5).astype(jnp.int32)
    pushed = active & (rank < count)
    return jnp.where(pushed[:, None], jnp.stack([jnp.cos(angle), jnp.sin(angle)]), 0.0).astype(dtype)


def wind_push(params: EnvParams, state: EnvState) -> jax.Array:
    """``(A, 2)``: the force of the wind on each agent in the transition out of ``state``."""
    on = state.t >= params.wind_start
    return jnp.where(on, jnp.asarray(params.wind_force, state.agent_pos.dtype), 0.0) * state.wind


def wind_equilibrium(params: EnvParams, state: EnvState) -> jax.Array:
    """``(A, 2)``: ``p* - g``, where the base controller settles each agent under the push of the
    transition out of ``state`` (``wind_push``), obstacles and other agents aside.

    The plant under ``u = g - p`` (``base_controller``) is ``v' = clip((1 - damping) v + (sensitivity
    (g - p) + F) / mass dt)``, ``p' = p + v' dt``. A fixed point has ``v' = v = 0`` (``p' = p``), so
    ``sensitivity (g - p*) + F = 0``: ``p* = g + F / sensitivity``. Damping, mass and dt set how it
    is approached, not where; the speed clip is inactive at ``v = 0``. Contact forces are left out
    (an equilibrium inside an obstacle or against another agent is not reached). It is the plant's
    ``sensitivity`` (not the nominal one) and the base controller at unit gain: a policy's
    ``kp`` moves it to ``g + F / (kp sensitivity)``. With integral action (``base_integral_gain > 0``)
    the equilibrium is the goal (``error_state`` does not use this then).
    """
    s = jnp.asarray(params.sensitivity, state.agent_pos.dtype)
    return wind_push(params, state) / jnp.where(s > 0, s, 1.0)


def reset_to(
    params: EnvParams, agent_pos, goal_pos, obstacle_pos, num_agents=None, key: jax.Array | None = None
) -> tuple[GraphObs, EnvState]:
    """A state from given positions, with zero velocities.

    ``agent_pos`` and ``goal_pos`` are ``(N, 2)`` with N <= max_agents (padded here), or, when
    ``num_agents`` is given, already padded to ``(max_agents, 2)`` with ``num_agents`` as data.
    ``obstacle_pos`` is ``(num_obstacles, 2)``. ``key`` draws the dropped links of the first
    observation and the wind (``draw_wind``) as ``reset`` does; it is needed only when
    ``params.link_drop_prob > 0`` or ``params.has_wind``.
    """
    agent_pos, goal_pos, obstacle_pos = (jnp.asarray(x, _float_dtype()) for x in (agent_pos, goal_pos, obstacle_pos))
    A, M = params.max_agents, params.num_obstacles
    for name, x in (("agent_pos", agent_pos), ("goal_pos", goal_pos), ("obstacle_pos", obstacle_pos)):
        if x.ndim != 2 or x.shape[-1] != 2:
            raise ValueError(f"{name} must have shape (count, 2), got {x.shape}")
    if agent_pos.shape != goal_pos.shape:
        raise ValueError(f"agent_pos and goal_pos must have the same shape, got {agent_pos.shape} and {goal_pos.shape}")
    if obstacle_pos.shape[0] != M:
        raise ValueError(f"obstacle_pos must have shape ({M}, 2) for num_obstacles={M}, got {obstacle_pos.shape}")
    if num_agents is None:
        N = agent_pos.shape[0]
        if not 1 <= N <= A:
            raise ValueError(f"agent_pos must hold between 1 and max_agents={A} agents, got {N}")
        pad = ((0, A - N), (0, 0))
        agent_pos, goal_pos = jnp.pad(agent_pos, pad), jnp.pad(goal_pos, pad)
        num_agents = N
    elif agent_pos.shape[0] != A:
        raise ValueError(f"with num_agents given, agent_pos must be padded to ({A}, 2), got {agent_pos.shape}")
    n = check_num_agents(num_agents, params.max_agents)
    if key is None and params.has_wind:
        raise ValueError("a key is needed to draw the wind (wind_force > 0): pass key")
    mask = (jnp.arange(A) < n)[:, None]
    return _initial_state(params, agent_pos * mask, goal_pos * mask, obstacle_pos, n, key)


def _initial_state(params, agent_pos, goal_pos, obstacle_pos, n, key=None):
    A = params.max_agents
    vel = jnp.zeros_like(agent_pos)
    mask = (jnp.arange(A) < n)[:, None]
    w0 = jnp.concatenate([agent_pos - goal_pos, vel], axis=-1) * mask  # w_0 = e_0 (about the goal)
    # drawn only where it may blow: without wind the program is the one without the wind fields
    wind = draw_wind(wind_key(key), params, n) if key is not None and params.has_wind else jnp.zeros_like(agent_pos)
    state = EnvState(
        agent_pos=agent_pos,
        agent_vel=vel,
        goal_pos=goal_pos,
        obstacle_pos=obstacle_pos,
        num_agents=jnp.asarray(n, jnp.int32),
        t=jnp.zeros((), jnp.int32),
        disturbance=w0,
        wind=wind,
        integral=jnp.zeros_like(agent_pos),
    )
    return observe(state, params, graph_key(key, params.link_drop_prob)), state


# --------------------------------------------------------------------------------------------
# dynamics


@struct.dataclass
class Contacts:
    """The pairs that may touch: agent a and collider ``P`` of ``[agents, obstacles]``, as ``(A, P)``
    arrays (every collider with dense pairs; those in the cells around a with ``contact_cells``)."""

    dx: jax.Array  # p_a - p_other, by components
    dy: jax.Array
    dist: jax.Array
    dist_min: jax.Array  # the sum of the two radii
    valid: jax.Array  # a real pair of an active agent and another active collider
    with_agent: jax.Array  # the other is an agent (else an obstacle)
    overflow: jax.Array | None  # (A,) colliders left unread (contact cells only)


def contact_cells(params: EnvParams) -> bool:
    """Static: whether contacts are read from cells (``EnvParams.neighbour_capacity > 0`` with
    concrete radii, margin and world) instead of every pair."""
    fields = (params.agent_radius, params.obstacle_radius, params.contact_margin, params.world_size)
    return params.neighbour_capacity > 0 and all(_is_concrete(f) and np.ndim(f) == 0 for f in fields)


def contact_reach(params: EnvParams) -> float:
    """The cells' side: the largest contact distance and ``CONTACT_REACH_MARGINS`` margins."""
    touch = max(2 * float(params.agent_radius), float(params.agent_radius) + float(params.obstacle_radius))
    return touch + CONTACT_REACH_MARGINS * float(params.contact_margin)


def contact_pairs(params: EnvParams, agent_pos, obstacle_pos, agent_mask) -> Contacts:
    """The agent-collider pairs of the contact forces and collision counts (``Contacts``)."""
    A, M = agent_pos.shape[0], obstacle_pos.shape[0]
    others = jnp.concatenate([agent_pos, obstacle_pos])
    other_mask = jnp.concatenate([agent_mask, jnp.ones((M,), bool)])
    if contact_cells(params):
        reach = contact_reach(params)
        c = cell_candidates(
            others,
            other_mask,
            world_size=2.0 * float(params.world_size) + 2.0 * reach,
            cell_size=reach,
            run_capacity=CONTACT_RUN_CAPACITY,
            queries=A,
        )
        idx, valid, overflow = c.index, c.read, c.cell_overflow
        dx = agent_pos[:, 0][:, None] - others[idx, 0]
        dy = agent_pos[:, 1][:, None] - others[idx, 1]
        dist = safe_sqrt(dx * dx + dy * dy)
        with_agent = idx < A
    else:
        dx, dy, dist = _pairwise(agent_pos, others)
        valid = agent_mask[:, None] & other_mask[None, :] & ~jnp.eye(A, A + M, dtype=bool)
        with_agent = jnp.broadcast_to(jnp.arange(A + M) < A, valid.shape)
        overflow = None
    dist_min = jnp.where(with_agent, 2 * params.agent_radius, params.agent_radius + params.obstacle_radius).astype(
        dist.dtype
    )
    return Contacts(dx, dy, dist, dist_min, valid, with_agent, overflow)


def _contact_forces(params: EnvParams, c: Contacts):
    """Softplus-penetration contact force on every agent from the colliders of its pairs ``c``."""
    k = params.contact_margin
    penetration = jax.nn.softplus(-(c.dist - c.dist_min) / k) * k
    scale = jnp.where(c.valid, params.contact_force * penetration / jnp.where(c.dist > 0, c.dist, 1.0), 0.0)
    return jnp.stack([(scale * c.dx).sum(axis=1), (scale * c.dy).sum(axis=1)], axis=-1)


def physics(
    params: EnvParams,
    state: EnvState,
    action: jax.Array,
    mass=None,
    damping=None,
    sensitivity=None,
    push=None,
    contacts: Contacts | None = None,
) -> tuple[jax.Array, jax.Array]:
    """The noise-free map ``(p, v), u -> (p', v')``: f in the paper's eq. (1).

    ``mass``, ``damping``, ``sensitivity`` (may be traced) replace the values of ``params``: a
    model ``f_nom`` whose constants are data, so a sweep over model mismatch is one program.
    ``push`` (``(A, 2)``, e.g. ``wind_push``) is an external force added to the others; ``None``
    adds nothing (not even a zero). ``contacts``: the state's ``contact_pairs``, where the caller
    has them already (they depend on the positions and radii only).
    """
    mass = params.mass if mass is None else mass
    damping = params.damping if damping is None else damping
    sensitivity = params.sensitivity if sensitivity is None else sensitivity
    mask = state.agent_mask
    if contacts is None:
        contacts = contact_pairs(params, state.agent_pos, state.obstacle_pos, mask)
    force = sensitivity * action + _contact_forces(params, contacts)
    if push is not None:
        force = force + push
    vel = state.agent_vel * (1.0 - damping) + force / mass * params.dt
    speed = _safe_norm(vel)
    over = speed > params.max_speed
    vel = jnp.where(over[:, None], vel / jnp.where(over, speed, 1.0)[:, None] * params.max_speed, vel)
    pos = state.agent_pos + vel * params.dt
    m = mask[:, None]
    return jnp.where(m, pos, state.agent_pos), jnp.where(m, vel, state.agent_vel)


def integrate(params: EnvParams, state: EnvState) -> jax.Array:
    """``(A, 2)``: the base controller's integrator after the transition out of ``state``,
    ``z + (g - p) dt`` from the state before the step (forward Euler), zero in padded slots. The
    plant (``step``) and the nominal model (``Navigation.nominal_model``) both use it: it is the
    controller's state, not the plant's, so no disturbance or model mismatch reaches it."""
    m = state.agent_mask[:, None]
    return jnp.where(m, state.integral + (state.goal_pos - state.agent_pos) * params.dt, 0.0)


def sample_disturbance(key: jax.Array, params: EnvParams, t, shape) -> jax.Array:
    """``w_t = std * N(0, I) * exp(-decay * t)``, t = 1, 2, ... (position part first)."""
    scale = params.disturbance_std * jnp.exp(-params.disturbance_decay * jnp.asarray(t, _float_dtype()))
    return scale * jax.random.normal(key, shape, _float_dtype())


def step(key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams, disturbance=None):
    """Advance one step: ``x_t = f(x_{t-1}, u_{t-1}) + w_t`` (paper, eq. 1).

    Args:
      key: PRNG key for the disturbance (unused when ``disturbance`` is given) and, when
        ``params.link_drop_prob > 0``, for the dropped links (``link_key(key)``, a stream
        independent of the disturbance's): pass a fresh key at every step.
      action: ``(max_agents, 2)`` control u, before the sensitivity factor. An agent whose
        action has a NaN or inf applies no force this step (so it cannot poison the others
        through contact forces) and is flagged in ``info.nonfinite_action``.
      disturbance: ``None`` samples the decaying process; an ``(max_agents, 4)`` array
        ``[dp, dv]`` is injected exactly.

    Returns ``(obs, state, rewards (A,), done (), info)``. Every agent's reward is its own; the
    team reward (their sum) is what the paper's agents share.
    """
    A = params.max_agents
    action = jnp.asarray(action)
    if action.shape != (A, 2):
        raise ValueError(f"action must have shape (max_agents, 2) = ({A}, 2), got {action.shape}")
    action = action.astype(state.agent_pos.dtype)
    nonfinite = ~jnp.isfinite(action).all(axis=-1)
    action = jnp.where(nonfinite[:, None], 0.0, action)
    mask = state.agent_mask
    t = state.t + 1
    if disturbance is None:
        disturbance = sample_disturbance(key, params, t, (A, DISTURBANCE_DIM))
    else:
        disturbance = jnp.asarray(disturbance, state.agent_pos.dtype)
        if disturbance.shape != (A, DISTURBANCE_DIM):
            raise ValueError(f"disturbance must have shape ({A}, {DISTURBANCE_DIM}), got {disturbance.shape}")
    disturbance = disturbance * mask[:, None]

    pairs = contact_pairs(params, state.agent_pos, state.obstacle_pos, mask)  # the plant's and the model's
    pos, vel = physics(
        params, state, action, push=wind_push(params, state) if params.has_wind else None, contacts=pairs
    )
    pos, vel = pos + disturbance[:, :2], vel + disturbance[:, 2:]
    if params.has_model_mismatch or params.has_wind:  # the nominal model knows no wind
        pos_nom, vel_nom = physics(params.nominal, state, action, contacts=pairs)
        observed_w = jnp.concatenate([pos - pos_nom, vel - vel_nom], axis=-1) * mask[:, None]
    else:
        observed_w = disturbance  # e_t - f_nom(e_{t-1}, u_{t-1}) is exactly the injected noise

    new_state = state.replace(agent_pos=pos, agent_vel=vel, t=t, disturbance=observed_w)
    if params.has_integral:  # without it nothing is computed: z stays 0
        new_state = new_state.replace(integral=integrate(params, state))
    rewards, info = _rewards(params, new_state)
    info = info.replace(nonfinite_action=nonfinite & mask)
    if info.contact_overflow is not None:  # the forces' cells too, read at the state before the step
        info = info.replace(contact_overflow=jnp.maximum(pairs.overflow, info.contact_overflow))
    done = t >= params.episode_length
    return observe(new_state, params, graph_key(key, params.link_drop_prob)), new_state, rewards, done, info


def _rewards(params: EnvParams, state: EnvState) -> tuple[jax.Array, StepInfo]:
    mask = state.agent_mask
    goal_dist = _safe_norm(state.agent_pos - state.goal_pos)
    reached = goal_dist < params.goal_threshold
    c = contact_pairs(params, state.agent_pos, state.obstacle_pos, mask)
    touching = c.valid & (c.dist < c.dist_min)
    n_contacts = (touching & c.with_agent).sum(axis=1).astype(jnp.int32)
    hit_obstacle = (touching & ~c.with_agent).any(axis=1) & mask
    r = jnp.where(reached, params.goal_reward, -goal_dist)
    r = r - params.collision_penalty * n_contacts - params.collision_penalty * hit_obstacle
    info = StepInfo(
        goal_reached=reached & mask,
        agent_collisions=n_contacts,
        obstacle_collisions=hit_obstacle,
        nonfinite_action=jnp.zeros(mask.shape, bool),
        contact_overflow=c.overflow,
    )
    return jnp.where(mask, r, 0.0), info


# --------------------------------------------------------------------------------------------
# observations and graphs


def entity_arrays(state: EnvState, params: EnvParams):
    """Positions, velocities, "goals", types and mask of all E entities [agents, goals, obstacles]."""
    A, M = params.max_agents, params.num_obstacles
    mask = state.agent_mask
    pos = jnp.concatenate([state.agent_pos, state.goal_pos, state.obstacle_pos])
    vel = jnp.concatenate([state.agent_vel, jnp.zeros((A + M, 2), pos.dtype)])
    goal = jnp.concatenate([state.goal_pos, state.goal_pos, state.obstacle_pos])  # a landmark's goal is itself
    etype = jnp.concatenate([jnp.full((A,), AGENT), jnp.full((A,), GOAL), jnp.full((M,), OBSTACLE)]).astype(jnp.int32)
    emask = jnp.concatenate([mask, mask, jnp.ones((M,), bool)])
    return pos, vel, goal, etype, emask


def communication_graph(
    pos: jax.Array, entity_mask: jax.Array, comm_radius, link_drop_prob=0.0, key=None, symmetric=True
) -> tuple[jax.Array, jax.Array]:
    """The communication graph ``G_c`` the policy sees: ``(adj, edge_dist)``, both ``(E, E)``.

    ``adj[i, j]``: i hears j, i.e. two distinct active entities closer than ``comm_radius`` whose
    link is not dropped (``dropped_links``); ``edge_dist`` is their distance on links, 0 elsewhere.
    Every argument but ``pos``'s shape may be traced. A concrete ``link_drop_prob == 0`` draws
    nothing, so the graph is bit for bit the fault-free one.
    """
    *_, dist = _pairwise(pos, pos)
    adj = (dist > 0) & (dist < comm_radius) & entity_mask[:, None] & entity_mask[None, :]
    adj = drop_links(adj, key, link_drop_prob, symmetric)
    return adj, jnp.where(adj, dist, 0.0)


def observe(state: EnvState, params: EnvParams, key: jax.Array | None = None) -> GraphObs:
    """Observation of every agent, and the ego-independent graph of the environment.

    ``key`` draws the dropped links (``link_key`` of the reset/step key); only needed when
    ``params.link_drop_prob > 0``.
    """
    mask = state.agent_mask
    pos, vel, goal, etype, emask = entity_arrays(state, params)
    feats = jnp.where(emask[:, None], jnp.concatenate([vel, pos, goal], axis=-1), 0.0)
    agent_obs = jnp.concatenate([state.agent_vel, state.agent_pos, state.goal_pos - state.agent_pos], -1)
    agent_obs = jnp.where(mask[:, None], agent_obs, 0.0)
    if lists_only(params):  # no E^2 graph: the cell list's neighbour lists alone
        adj = edges = None
        neighbours = cell_list_neighbours(pos, emask, params)
    else:
        adj, edge_dist = communication_graph(
            pos, emask, params.comm_radius, params.link_drop_prob, key, params.link_drop_symmetric
        )
        edges = edge_dist[..., None]
        neighbours = from_adjacency(adj, edges, params.neighbour_capacity) if params.neighbour_capacity else None
    return GraphObs(
        neighbours=neighbours,
        agent_obs=agent_obs,
        nodes=feats,
        node_type=etype,
        node_mask=emask,
        adj=adj,
        edges=edges,
        frame=receiver_frame(feats),
        agent_node=jnp.arange(params.max_agents, dtype=jnp.int32),
        agent_mask=mask,
        disturbance=state.disturbance,
        u_base=base_controller(state, params),
        t=state.t,
    )


def lists_only(params: EnvParams) -> bool:
    """Static: whether the observation carries its graph as the cell list's neighbour lists alone
    (``neighbour_capacity > 0``, no dropped links, a concrete radius); otherwise the dense graph is
    built, and with ``neighbour_capacity > 0`` the lists are read off it (``from_adjacency``)."""
    if not params.neighbour_capacity:
        return False
    fields = (params.comm_radius, params.link_drop_prob, params.world_size)
    concrete = all(_is_concrete(f) and np.ndim(f) == 0 for f in fields)
    return concrete and float(params.link_drop_prob) == 0


def cell_list_neighbours(pos, emask, params: EnvParams) -> Neighbours:
    """``GraphObs.neighbours``: the cell list's ``neighbour_capacity`` nearest entities within
    ``comm_radius`` (``envs.neighbours.radius_neighbours``, cells of the radius)."""
    radius = float(params.comm_radius)
    found = radius_neighbours(
        pos,
        emask,
        radius,
        world_size=2.0 * params.world_size,
        cell_size=radius,
        capacity=params.neighbour_capacity,
        run_capacity=params.neighbour_row_capacity,
    )
    valid = found.valid & (found.distance > 0)  # the dense graph's 0 < d < radius (coincident ones excluded)
    return Neighbours(
        index=jnp.where(valid, found.index, -1),
        valid=valid,
        edges=jnp.where(valid, found.distance, 0.0)[..., None],
        overflow=found.overflow + found.cell_overflow,
    )


def receiver_frame(nodes: jax.Array) -> jax.Array:
    """``(E, 6)`` frame of every entity as a receiver: ``[v_i, p_i, p_i]`` from ``[v, p, g]``.

    A message ``j -> i`` then reads ``[v_j - v_i, p_j - p_i, g_j - p_i]``: for an agent receiver
    exactly the features of its own ego graph, and invariant to a shift of the whole world.
    """
    v, p = nodes[..., 0:2], nodes[..., 2:4]
    return jnp.concatenate([v, p, p], axis=-1)


def base_controller(state: EnvState, params: EnvParams | None = None) -> jax.Array:
    """``u_base = g - p`` per agent (the paper's proportional base controller at unit gain; the
    policy's ``kp`` scales it), zero in padded slots; with ``params.base_integral_gain = k_i > 0``
    ``u_base = (g - p) + k_i z`` (``EnvState.integral``). Without ``params``: proportional only."""
    u = state.goal_pos - state.agent_pos
    if params is not None and params.has_integral:
        u = u + jnp.asarray(params.base_integral_gain, u.dtype) * state.integral
    return jnp.where(state.agent_mask[:, None], u, 0.0)


def error_state(state: EnvState, params: EnvParams | None = None) -> jax.Array:
    """Stacked error coordinates ``e = [p - p*, v]`` of every agent, zero in padded slots: (A, 4).

    ``p*`` is the plant's equilibrium under the base controller (``wind_equilibrium``): the goal
    without wind (and without ``params``, which is then ``deviation``'s ``[p - g, v]``), the goal
    displaced by ``F / sensitivity`` on the agents the wind pushes from ``wind_start`` on. With
    integral action (``base_integral_gain > 0``) the base controller settles at the goal under the
    push too (``p* = g``, the integrator takes up the force): ``[p - g, v]``.
    """
    d = state.agent_pos - state.goal_pos
    if params is not None and params.has_wind:
        k = params.base_integral_gain
        if not params.has_integral:
            d = d - wind_equilibrium(params, state)
        elif not _is_concrete(k):  # a traced gain (a sweep): the displaced equilibrium where it is 0
            d = d - jnp.where(jnp.asarray(k) > 0, 0.0, wind_equilibrium(params, state))
    e = jnp.concatenate([d, state.agent_vel], axis=-1)
    return e * state.agent_mask[:, None]


# --------------------------------------------------------------------------------------------
# the scenario as a NetworkSystem


class Navigation(NetworkSystem):
    """The navigation scenario behind the protocol of ``envs.system`` (the module's functions)."""

    name = "navigation"
    params_class = EnvParams
    curve_metrics = ("goal_reach_rate", "collisions_per_agent")

    def run_prefix(self) -> str:
        return ""  # the paper's system: its runs are named as the paper's variants

    def nominal_scenario(self, params):
        """No wind, the model's mass, damping and sensitivity the plant's."""
        return params.replace(wind_force=0.0, nominal_mass=None, nominal_damping=None, nominal_sensitivity=None)

    def draw_episode(self, states, params, num_agents, stem, title=""):
        """Agents, goals, obstacles and links at every step (``envs.render.save_gif``)."""
        from envs.render import save_gif

        return [save_gif(states, params, f"{stem}.gif", title=title)]

    def params_from_dict(self, d: dict) -> EnvParams:
        d = dict(d)
        if "edge_radius" in d:  # the communication radius's name in run directories saved before the rename
            d["comm_radius"] = d.pop("edge_radius")
        return super().params_from_dict(d)

    def spec(self, params: EnvParams) -> SystemSpec:
        return SystemSpec(
            action_dim=ACTION_DIM,
            obs_dim=OBS_DIM,
            node_dim=NODE_DIM,
            edge_dim=EDGE_DIM,
            disturbance_dim=DISTURBANCE_DIM,
            num_node_types=NUM_TYPES,
            max_agents=params.max_agents,
            num_nodes=params.num_entities,
            episode_length=params.episode_length,
        )

    def reset(self, key, params, num_agents):
        return reset(key, params, num_agents)

    def step(self, key, state, action, params):
        return step(key, state, action, params)

    def nominal_model(self, state, action, params):
        pos, vel = physics(params.nominal, state, jnp.where(jnp.isfinite(action), action, 0.0))
        new = state.replace(agent_pos=pos, agent_vel=vel, t=state.t + 1)
        if params.has_integral:  # the controller's state, updated as the plant's (``integrate``)
            new = new.replace(integral=integrate(params, state))
        return new

    def base_controller(self, state, params):
        return base_controller(state, params)

    def error_state(self, state, params):
        """About the plant's equilibrium under the base controller (the goal displaced by the wind,
        the goal itself with integral action)."""
        return error_state(state, params)

    def deviation(self, state, params):
        """``[p - g, v]``, about the nominal model's equilibrium, the goal (the model knows no wind)."""
        return error_state(state)

    def episode_metrics(self, info: StepInfo, num_agents) -> dict:
        n = jnp.asarray(num_agents, jnp.float32)
        collided = (info.agent_collisions > 0) | info.obstacle_collisions
        out = {"goal_reach_rate": info.goal_reached[-1].sum() / n, "collisions_per_agent": collided.sum() / n}
        if info.contact_overflow is not None:  # the most colliders any step's contact cells left unread
            out["contact_overflow"] = jnp.max(jnp.sum(info.contact_overflow, axis=-1)).astype(jnp.float32)
        return out


def constant_density(params: EnvParams, num_agents: int, base_agents: int = 5) -> EnvParams:
    """The scenario at ``num_agents`` with ``params``' density and task, as a swarm grows.

    ``params`` (sized for ``base_agents``) sets the density: the world's side grows with
    ``sqrt(num_agents / base_agents)`` and the obstacles with ``num_agents / base_agents``; each goal
    is drawn in a box around its agent's start (``goal_spread``) whose mean offset, ``0.765
    goal_spread``, is the base task's mean start-to-goal distance (0.947 ``world_size`` for the
    paper's ``spawn_fraction`` 0.8: a start uniform in the world, a goal in its inner part), so every
    agent keeps the trip of the ``base_agents`` task; the communication radius and every physical
    constant stay. ``max_agents`` becomes ``num_agents``.
    """
    if not isinstance(num_agents, int) or num_agents < 1:
        raise ValueError(f"num_agents must be a positive int, got {num_agents!r}")
    grow = num_agents / base_agents
    return params.replace(
        max_agents=num_agents,
        world_size=params.world_size * grow**0.5,
        num_obstacles=int(round(params.num_obstacles * grow)),
        goal_spread=params.world_size * BASE_TRIP / BOX_MEAN_OFFSET,
    )


# the mean distance between a point uniform in [-1, 1]^2 and one uniform in [-0.8, 0.8]^2 (the paper's
# start and goal), and the mean norm of a point uniform in [-1, 1]^2 (both by 10^6 samples)
BASE_TRIP = 0.947
BOX_MEAN_OFFSET = 0.765


def spec(params: EnvParams) -> SystemSpec:
    """The sizes of the scenario ``params`` (``Navigation().spec``), for ``mad_gnn.policy.make_policy``."""
    return Navigation().spec(params)
