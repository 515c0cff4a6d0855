"""Power-grid frequency control: generators coupled through lines (swing equations), in pure JAX.

The network system (paper, eq. 1). Bus i carries a generator (classical machine model after Kron
reduction) with rotor angle delta_i (rad) and frequency deviation omega_i (rad/s from 60 Hz):

    d delta_i / dt = omega_i,
    M_i d omega_i / dt = P_i - D_i omega_i - sum_j b_ij sin(delta_i - delta_j) + u_i,

M_i inertia (pu s^2/rad on 100 MVA), D_i damping (pu s/rad), P_i net power (pu), b_ij the line
couplings (pu), u_i the controlled power injection (pu). The step map f integrates this over the
control interval ``dt`` with u held (zero-order hold) by ``substeps`` classical RK4 steps (1e-6 of a
fine ODE solution at the defaults, tests/test_power_grid.py). The disturbance is then added to the
state, ``x_t = f(x_{t-1}, u_{t-1}) + w_t``: load and renewable fluctuations, power impulses through
each machine's inertia, ``w_t,i = [0, sigma N(0, 1) exp(-lambda t) / M_i]`` (decaying, so w is in
l_p), after an initial deviation from the equilibrium ``w_0 = x_0 - x*`` (angles, and frequencies
from impulses of ``init_impulse_std``).

G_d is the lines (b_ij > 0). G_c is the lines too (``comm_graph="lines"``), or the buses closer
than ``comm_radius`` (``"radius"``); ``link_drop_prob`` drops links at every step from a key
derived from the step key (``envs.links``, the stream navigation draws from too). Communication
faults act only on the graph the policy sees, never on the physics.

Angles' common mode. The dynamics depend on angle differences only: shifting every angle by the
same constant is again a solution, and after a disturbance the absolute angles settle at the
equilibrium plus a common constant (the integral of the centre-of-inertia frequency), which is
*not* zero. So stability (Assumption 1, Corollary 1) is stated in centre-of-inertia coordinates:
the error state is ``e_i = [delta_i - delta_COI - (delta*_i - delta*_COI), omega_i]`` with
``delta_COI = sum_i M_i delta_i / sum_i M_i`` (``error_state``). It converges to 0 under the droop
base controller while the absolute angles may drift by a common constant. The observations are
frame-relative: a message j -> i reads the relative angle error ``e_j - e_i`` (line-angle
coordinates), in which the common mode cancels.

Base controller (Assumption 1): droop, ``u_base,i = -k_i omega_i`` with ``k_i = droop * M_i`` (a
common per-unit droop on each machine's base; ratings, and so gains, scale with inertia). With D, k
> 0 (and the equilibrium's line angles under pi/2) the linearised grid is exponentially stable in
the error coordinates: every mode but the common angle, which they remove, is damped.

Secondary control (``base_integral_gain = k_I > 0``): distributed averaging integral (DAI) control
(Simpson-Porco et al. 2013; Zhao, Mallada and Dorfler 2015), ``u_base,i = -k_i (omega_i + k_I z_i)``
with the controller's state ``z_i`` (``GridState.integral``) integrating the frequency and averaged
with the neighbours over the model's lines, ``z_i <- z_i + dt (omega_i - c (z_i - mean_{j ~ i} z_j))``
(``c = base_consensus_gain``; ``D^-1 L``, L the lines' Laplacian, has its eigenvalues in [0, 2], so
the averaging is stable for ``c dt < 1`` on any grid). At a steady state the frequencies are equal,
``omega 1 = c D^-1 L z``, so ``L z = (omega / c) d`` and, summing over the buses (``1' L = 0``),
``omega = 0``; then ``L z = 0``: the z_i are equal, so a sustained power change is
shared in proportion to k_i and the frequency returns to 0, where droop alone leaves the offset
``sum dP / sum (k + D)``. The error state is then about that equilibrium, at omega = 0.

Disturbance reconstruction (Corollary 1's w): ``obs.disturbance = x_t - f_nom(x_{t-1}, u_{t-1})``
in absolute coordinates (each bus's residual is local: f_nom at bus i reads its neighbours only),
with ``w_0 = x_0 - x*`` (the initial angle deviation has zero centre of inertia, so w_0 is e_0).
The nominal model f_nom differs from the plant under model mismatch: ``nominal_inertia_scale`` and
``nominal_damping_scale`` (the model's M and D are the plant's times these), and tripped lines
(``num_line_trips`` lines, drawn at reset among those whose loss keeps the grid connected, are
lost in the plant at t = 0 but not in the model). Inertia and damping do not move the equilibrium,
so their residual vanishes there; a trip moves the plant's equilibrium (solved at reset by
Newton's method, ``GridState.grid.delta_eq``), so its residual stays nonzero: w is then not in
l_p, and Corollary 1's hypothesis does not hold (the error state is measured about the plant's
new equilibrium).

Reward (per agent): ``r_i = -(q_freq omega_i^2 + q_angle e_delta,i^2 + q_control u_i^2)``, with
q_freq = 1 s^2/rad^2, q_control = 1 /pu^2, q_angle = 0: 1 rad/s (0.16 Hz) of frequency deviation
costs as much as 1 pu (100 MW) of control power, and the frequency is what primary control is
judged by. At the default initial deviation (angles 0.1 rad, frequencies ~0.5 rad/s) the first
step's reward is -0.3 to -0.6 per agent (ieee39 and synthetic grids of 5-10 buses), 0 at
equilibrium; droop-only episodes return about -9 (5 buses) to -36 (ieee39), the LQR about half.

Instances (``instance``):
  * ``"synthetic"``: a random connected grid of ``num_agents`` buses sampled at reset: buses
    uniform in a square of side sqrt(N) (unit density); the minimum spanning tree of their
    distances plus each other pair closer than ``extra_line_radius`` with probability
    ``extra_line_prob``; b_ij, M_i, D_i uniform in ``susceptance_range``, ``inertia_range``,
    ``damping_range``; equilibrium angles delta* ~ N(0, delta_star_std^2) and ``P_i = sum_j b_ij
    sin(delta*_i - delta*_j)``, so the equilibrium is exact and sum_i P_i = 0.
  * ``"ieee39"``: the IEEE 39-bus New England system Kron-reduced to its 10 generators
    (``envs.ieee39``: PYPOWER's case39 power flow, H and x'_d of Athay et al. 1979), with
    ``D_i = ieee39_damping * M_i`` (the source has no damping; 0.05 /s totals 1.3 pu/pu of the
    62.5 pu load, in Kundur's typical 1-2); num_agents must be 10.
  * ``"explicit"``: a given grid (``grid_b``, ``grid_inertia``, ``grid_damping``, ``grid_delta``,
    optional ``grid_positions``); num_agents must be its size.

Padding: A = ``max_agents`` slots, the first ``num_agents`` active (data: one program serves every
team size); padded slots have no lines, carry zero state, input, reward and features.

The centralized LQR of the linearised grid for the reward's cost (``lqr_gain``, ``lqr_action``) is
a reference baseline: the Jacobian of the nominal one-step map at the equilibrium (jax.jacfwd) in
the error coordinates, where the common mode is an eigenvalue 0, and the discrete Riccati equation
solved in pure JAX by the structure-preserving doubling algorithm.

Reference controllers (``PowerGrid.reference_controllers``, ``mad-gnn evaluate --controller``):
``lqr``, that LQR with its gain solved at each episode's reset for that episode's grid, and
``monotone``, the monotone per-bus controller of Cui et al. (2022) (``envs.monotone``), ``u_i =
phi(u_base,i)``, fitted on the scenario by Adam through the swing dynamics.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import ieee39, links, monotone
from envs.neighbours import from_adjacency
from envs.system import (
    GraphObs,
    Neighbours,
    NetworkSystem,
    ReferenceController,
    SystemSpec,
    check_field,
    check_num_agents,
    is_concrete,
    need,
)

ACTION_DIM = 1
DISTURBANCE_DIM = 2  # [w_delta, w_omega]
OBS_DIM = 6  # [omega, power imbalance, P, M, D, k]
NODE_DIM = 7  # [angle error, omega, power imbalance, P, M, D, k]
EDGE_DIM = 2  # [b_ij, b_ij cos(delta*_i - delta*_j)]
NUM_TYPES = 1
INSTANCES = ("synthetic", "ieee39", "explicit")
COMM_GRAPHS = ("lines", "radius")
NEVER = 2**30  # the step time of a grid without a power step
STEP_SALT = 0x53544550  # "STEP": the power steps' stream, folded into the episode's grid key
NEWTON_ITERATIONS = 20  # the tripped grid's equilibrium (quadratic convergence from delta*)


# --------------------------------------------------------------------------------------------
# parameters

# What a physical constant may be; anything else in a leaf is a placeholder that JAX put there.
_VALUE_TYPES = (int, float, np.number, np.ndarray, jax.Array, str)


def _all(pred):
    """A check of a leaf (or a tuple of leaves): numbers only; an array is checked elementwise."""

    def ok(v):
        try:
            x = np.asarray(v, float)
        except (TypeError, ValueError):
            return False
        return bool(np.all(np.isfinite(x)) and np.all(pred(x)))

    return ok


def _range_ok(lo_ok):
    def ok(v):
        try:
            lo, hi = (float(x) for x in v)
        except (TypeError, ValueError):
            return False
        return np.isfinite(lo) and np.isfinite(hi) and lo_ok(lo) and lo <= hi

    return ok


@functools.lru_cache(maxsize=64)
def _connected(adj: tuple) -> bool:
    a = np.asarray(adj, bool)
    seen = np.zeros(len(a), bool)
    seen[0] = True
    for _ in range(len(a)):
        seen = seen | a[seen].any(axis=0)
    return bool(seen.all())


@struct.dataclass
class PowerGridParams:
    """Every constant of the grid; physical constants are pytree leaves (a sweep is a ``vmap``).

    Static (shape-setting or structural): ``instance``, ``max_agents``, ``episode_length``,
    ``substeps`` (RK4 steps per control interval), ``comm_graph``, ``num_line_trips``, and the
    ``grid_*`` arrays of an explicit grid (nested tuples, so the class stays hashable).
    Units: rad, rad/s, s, pu on 100 MVA. Ranges are ``(low, high)`` of a uniform draw.
    ``num_line_trips`` on a synthetic grid trips at most its lines off a spanning tree (a tree
    grid trips none); on a fixed grid it is checked here. A sweep over a leaf: ``jax.vmap(lambda
    v: f(params.replace(field=v)))(values)`` (the check skips traced values).
    """

    instance: str = struct.field(pytree_node=False, default="synthetic")
    max_agents: int = struct.field(pytree_node=False, default=10)
    episode_length: int = struct.field(pytree_node=False, default=50)
    substeps: int = struct.field(pytree_node=False, default=20)
    comm_graph: str = struct.field(pytree_node=False, default="lines")
    num_line_trips: int = struct.field(pytree_node=False, default=0)
    grid_b: Any = struct.field(pytree_node=False, default=None)  # (N, N) line couplings b_ij
    grid_inertia: Any = struct.field(pytree_node=False, default=None)  # (N,) M_i
    grid_damping: Any = struct.field(pytree_node=False, default=None)  # (N,) D_i
    grid_delta: Any = struct.field(pytree_node=False, default=None)  # (N,) equilibrium angles delta*_i
    grid_positions: Any = struct.field(pytree_node=False, default=None)  # (N, 2), for comm_graph="radius"
    dt: float = 0.1  # control interval (s)
    droop: float = 2.0  # k_i = droop * M_i (1/s)
    inertia_range: tuple = (0.1, 0.3)  # M (pu s^2/rad): H = 19-57 s on 100 MVA
    damping_range: tuple = (0.005, 0.02)  # D (pu s/rad)
    susceptance_range: tuple = (1.0, 5.0)  # b (pu)
    delta_star_std: float = 0.1  # equilibrium angles (rad)
    extra_line_radius: float = 1.5  # lines beyond the spanning tree join buses closer than this (mean degree 2.5-3)
    extra_line_prob: float = 0.3
    ieee39_damping: float = 0.05  # D_i = ieee39_damping * M_i (1/s)
    comm_radius: float = 1.0  # G_c with comm_graph="radius" (synthetic: unit density; ieee39: 100 km)
    link_drop_prob: float = 0.0  # probability that a link of G_c is down at a step
    link_drop_symmetric: bool = True  # a dropped link is dropped in both directions
    init_angle_std: float = 0.1  # initial angle deviation (rad), zero centre of inertia
    init_impulse_std: float = 0.1  # initial power impulse (pu s): omega_i(0) = impulse_i / M_i
    disturbance_std: float = 0.01  # power impulse at t = 1 (pu s): the frequency jumps by it / M_i
    disturbance_decay: float = 0.1  # its decay per step
    q_freq: float = 1.0
    q_angle: float = 0.0
    q_control: float = 1.0
    nominal_inertia_scale: float = 1.0  # the model's M is the plant's times this
    nominal_damping_scale: float = 1.0  # the model's D is the plant's times this
    # sustained disturbances, unknown to the model: a power step of this many pu at one random bus,
    # load or generation (its sign drawn), and a generator trip (one random bus with P_i > 0 loses
    # P_i), from a time drawn uniformly in step_window (steps, inclusive)
    power_step: float = 0.0
    # the model reads the plant's breaker positions: a tripped line is out of the model's lines too,
    # and the model's equilibrium is the plant's (a control room knows its breakers within seconds)
    breaker_telemetry: bool = struct.field(pytree_node=False, default=False)
    generator_trip: bool = struct.field(pytree_node=False, default=False)
    step_window: tuple = struct.field(pytree_node=False, default=(1, 10))
    # distributed averaging integral (secondary) control in the base controller: k_I (1/s), 0: droop
    # only (0.5 settles the synthetic grids' steps within 100-200 steps); and the gain c (1/s) of
    # its averaging with the neighbours' mean over the model's lines (stable for c dt < 1)
    base_integral_gain: float = 0.0
    base_consensus_gain: float = 8.0
    # > 0: the large-network mode. The lines are kept as lists of this many per bus (Grid.lines), on
    # which every step's physics and averaging run in O(A K); the observation carries G_c as
    # neighbour lists (GraphObs.neighbours; alone, without the (A, A) graph, when G_c is the lines
    # and no link drops), on which the policy's graph networks do E K work instead of E^2. A bus
    # with more lines than that loses its last ones from the plant, the model and G_c alike,
    # counted in the ``line_overflow`` and ``graph_overflow`` metrics
    neighbour_capacity: int = struct.field(pytree_node=False, default=0)

    def __post_init__(self):
        for f in ("inertia_range", "damping_range", "susceptance_range", "step_window"):  # JSON gives lists
            if isinstance(getattr(self, f), list):
                object.__setattr__(self, f, tuple(getattr(self, f)))
        for f in ("grid_b", "grid_inertia", "grid_damping", "grid_delta", "grid_positions"):
            v = getattr(self, f)
            if v is not None and not isinstance(v, tuple):
                object.__setattr__(self, f, _as_tuple(v))

        need(self, self.instance in INSTANCES, "instance", f"must be one of {INSTANCES}")
        need(self, self.comm_graph in COMM_GRAPHS, "comm_graph", f"must be one of {COMM_GRAPHS}")
        for f in ("max_agents", "episode_length", "substeps", "num_line_trips", "neighbour_capacity"):
            v = getattr(self, f)
            least = 0 if f in ("num_line_trips", "neighbour_capacity") else 1
            need(
                self,
                isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= least,
                f,
                f"must be an int >= {least}",
            )
        self._check_fixed_grid()

        def check(field, ok, what):
            v = getattr(self, field)
            if not all(isinstance(x, _VALUE_TYPES) for x in (v if isinstance(v, tuple) else (v,))):
                return  # a placeholder of JAX's (None, ArgInfo, ... when it rebuilds the tree), not a value
            check_field(self, field, ok, what)  # skips traced values (a vmapped sweep)

        positive = ("dt", "comm_radius", "nominal_inertia_scale", "nominal_damping_scale", "extra_line_radius")
        for f in positive:
            check(f, _all(lambda x: x > 0), "must be a finite number > 0")
        nonneg = (
            "droop",
            "delta_star_std",
            "ieee39_damping",
            "init_angle_std",
            "init_impulse_std",
            "disturbance_std",
            "disturbance_decay",
            "q_freq",
            "q_angle",
            "q_control",
        )
        for f in nonneg:
            check(f, _all(lambda x: x >= 0), "must be a finite number >= 0")
        for f in ("link_drop_prob", "extra_line_prob"):
            check(f, _all(lambda x: (x >= 0) & (x <= 1)), "must be a probability in [0, 1]")
        for f in ("inertia_range", "damping_range", "susceptance_range"):
            check(f, _range_ok(lambda lo: lo > 0), "must be (low, high) with 0 < low <= high")
        v = self.link_drop_symmetric
        need(self, not isinstance(v, (int, float, str)) or isinstance(v, bool), "link_drop_symmetric", "must be a bool")
        check("power_step", _all(lambda x: x >= 0), "must be a finite number >= 0")
        check("base_integral_gain", _all(lambda x: x >= 0), "must be a finite number >= 0 (0: droop only)")
        check(
            "base_consensus_gain",
            _all(lambda x: x >= 0),
            "must be a finite number >= 0 (the averaging is stable for base_consensus_gain * dt < 1)",
        )
        need(self, isinstance(self.generator_trip, bool), "generator_trip", "must be a bool")
        need(self, isinstance(self.breaker_telemetry, bool), "breaker_telemetry", "must be a bool")
        w = self.step_window
        need(
            self,
            isinstance(w, tuple) and len(w) == 2 and all(isinstance(x, int) and x >= 0 for x in w) and w[0] <= w[1],
            "step_window",
            "must be (first, last) steps with 0 <= first <= last",
        )

    def _check_fixed_grid(self):
        if self.instance == "ieee39":
            need(
                self,
                self.max_agents >= len(ieee39.GEN_BUS),
                "max_agents",
                f"must be >= {len(ieee39.GEN_BUS)} for instance='ieee39' (its generators)",
            )
        if self.instance != "explicit":
            for f in ("grid_b", "grid_inertia", "grid_damping", "grid_delta", "grid_positions"):
                need(self, getattr(self, f) is None, f, "is only for instance='explicit'")
        else:
            for f in ("grid_b", "grid_inertia", "grid_damping", "grid_delta"):
                need(self, getattr(self, f) is not None, f, "must be given for instance='explicit'")
            b = np.asarray(self.grid_b, float)
            need(
                self, b.ndim == 2 and b.shape[0] == b.shape[1] and b.shape[0] >= 1, "grid_b", "must be a square matrix"
            )
            n = b.shape[0]
            need(
                self,
                np.all(np.isfinite(b)) and np.all(b >= 0) and np.allclose(b, b.T) and np.all(np.diag(b) == 0),
                "grid_b",
                "must be symmetric, finite, >= 0 with a zero diagonal",
            )
            need(self, self.max_agents >= n, "max_agents", f"must be >= the explicit grid's {n} buses")
            for f, lo in (("grid_inertia", 0.0), ("grid_damping", 0.0)):
                x = np.asarray(getattr(self, f), float)
                need(
                    self,
                    x.shape == (n,) and np.all(np.isfinite(x)) and np.all(x > lo),
                    f,
                    f"must be {n} finite numbers > 0",
                )
            x = np.asarray(self.grid_delta, float)
            need(self, x.shape == (n,) and np.all(np.isfinite(x)), "grid_delta", f"must be {n} finite angles")
            if self.grid_positions is not None:
                x = np.asarray(self.grid_positions, float)
                need(self, x.shape == (n, 2) and np.all(np.isfinite(x)), "grid_positions", f"must have shape ({n}, 2)")
            need(
                self,
                self.comm_graph != "radius" or self.grid_positions is not None,
                "grid_positions",
                "must be given for comm_graph='radius'",
            )
        if self.instance != "synthetic":
            b = _fixed_arrays(self)["b"]
            need(
                self,
                _connected(tuple(map(tuple, b > 0))),
                "grid_b" if self.instance == "explicit" else "instance",
                "must be a connected grid (every bus reachable over lines)",
            )
            n_lines, n = int((np.triu(b, 1) > 0).sum()), b.shape[0]
            need(
                self,
                self.num_line_trips <= n_lines - (n - 1),
                "num_line_trips",
                f"must leave a spanning tree: at most {n_lines - (n - 1)} of this grid's {n_lines} lines",
            )

    @property
    def fixed_size(self) -> int | None:
        """The number of buses of an ieee39/explicit grid (None for synthetic)."""
        if self.instance == "ieee39":
            return len(ieee39.GEN_BUS)
        if self.instance == "explicit":
            return len(self.grid_b)
        return None

    @property
    def power_step_on(self) -> bool:
        """Some sustained power step is drawn (``power_step`` not known to be 0, or a generator trip)."""
        v = self.power_step
        return self.generator_trip or not (is_concrete(v) and float(np.asarray(v)) == 0.0)

    @property
    def has_integral(self) -> bool:
        """Static: whether the base controller carries DAI's state. False only for a concrete
        ``base_integral_gain`` of 0 (then nothing of it is computed); a traced one counts."""
        k = self.base_integral_gain
        return not is_concrete(k) or bool(np.any(np.asarray(k) != 0))

    @property
    def nominal_is_plant(self) -> bool:
        """The model is the plant: no trip, no power step, the model's constants the plant's."""
        scales = (self.nominal_inertia_scale, self.nominal_damping_scale, self.power_step)
        exact = (1.0, 1.0, 0.0)
        return (
            (self.num_line_trips == 0 or self.breaker_telemetry)
            and not self.generator_trip
            and all(is_concrete(s) and float(np.asarray(s)) == e for s, e in zip(scales, exact))
        )


def _as_tuple(x):
    x = np.asarray(x, float)
    return tuple(_as_tuple(r) for r in x) if x.ndim > 1 else tuple(float(v) for v in x)


def _fixed_arrays(params: PowerGridParams) -> dict:
    """numpy arrays of an ieee39/explicit grid, unpadded (damping of ieee39 without its scale)."""
    if params.instance == "ieee39":
        return {
            "b": np.asarray(ieee39.B_RED, float),
            "inertia": ieee39.inertia(),
            "delta": np.asarray(ieee39.DELTA_STAR, float),
            "positions": np.asarray(ieee39.POSITIONS, float),
        }
    n = len(params.grid_b)
    pos = np.zeros((n, 2)) if params.grid_positions is None else np.asarray(params.grid_positions, float)
    return {
        "b": np.asarray(params.grid_b, float),
        "inertia": np.asarray(params.grid_inertia, float),
        "damping": np.asarray(params.grid_damping, float),
        "delta": np.asarray(params.grid_delta, float),
        "positions": pos,
    }


# --------------------------------------------------------------------------------------------
# state


@struct.dataclass
class Couplings:
    """Line couplings as per-bus lists, the sparse form of a ``(A, A)`` matrix b: ``b[i, k]`` joins bus
    i to bus ``index[i, k]`` (``-1`` and 0 where there is no line). ``line_flows`` takes either form."""

    index: jax.Array  # (A, K) int32
    b: jax.Array  # (A, K)


@struct.dataclass
class LineLists:
    """The grid's lines as fixed-capacity lists (``PowerGridParams.neighbour_capacity = K > 0``): every
    bus's first K model lines in bus order, with the plant's and the model's couplings on each
    (a tripped line is 0 in ``b``); ``overflow[i]`` the lines of bus i beyond K, left out of the
    simulated plant, its model and G_c alike (the ``line_overflow`` metric)."""

    index: jax.Array  # (A, K) int32, -1 where there is no line
    b: jax.Array  # (A, K) the plant's couplings
    b_nom: jax.Array  # (A, K) the model's
    overflow: jax.Array  # (A,) int32

    def linked(self, mask):
        """``(j, a)``: each entry's bus (0 where there is none) and whether it is a line between two
        active buses, ``(A, K)`` each."""
        j = jnp.maximum(self.index, 0)
        return j, (self.index >= 0) & mask[:, None] & mask[j]

    def plant(self) -> Couplings:
        return Couplings(self.index, self.b)

    def model(self) -> Couplings:
        return Couplings(self.index, self.b_nom)


def line_lists(b_plant: jax.Array, b_model: jax.Array, capacity: int) -> LineLists:
    """``LineLists`` of the dense couplings (once per episode, at reset); the plant's lines are among
    the model's (trips only remove lines)."""
    nb = from_adjacency(b_model > 0, b_model[..., None], capacity)
    at = jnp.maximum(nb.index, 0)
    plant = jnp.where(nb.valid, jnp.take_along_axis(b_plant, at, axis=-1), 0.0)
    return LineLists(index=nb.index, b=plant, b_nom=nb.edges[..., 0], overflow=nb.overflow)


@struct.dataclass
class Grid:
    """One episode's grid, padded to A slots (padded: no lines, M = 1, everything else 0)."""

    b: jax.Array  # (A, A) the plant's line couplings (tripped lines removed)
    b_nom: jax.Array  # (A, A) the model's (every line)
    inertia: jax.Array  # (A,) plant M
    damping: jax.Array  # (A,) plant D
    power: jax.Array  # (A,) P
    delta_star: jax.Array  # (A,) the model's equilibrium angles
    delta_eq: jax.Array  # (A,) the plant's equilibrium angles (delta_star without trips)
    positions: jax.Array  # (A, 2)
    tripped: jax.Array  # (A, A) bool, lines lost in the plant
    eq_residual: jax.Array  # () max |P - flows| at delta_eq (Newton's residual; 0 without trips)
    power_step: jax.Array  # (A,) the plant's sustained power change, unknown to the model (zeros without one)
    step_time: jax.Array  # () int32, the first step from which it acts (NEVER without one)
    delta_after: jax.Array  # (A,) the plant's equilibrium angles under droop once the step acts
    omega_after: jax.Array  # () the common frequency the droop-controlled plant settles at then
    # the lines as lists (neighbour_capacity > 0): every step's physics, G_c and averaging read them,
    # O(A K) instead of O(A^2); None: the dense b and b_nom
    lines: LineLists | None = None

    def plant_couplings(self):
        """The plant's b, as lists where the grid has them."""
        return self.b if self.lines is None else self.lines.plant()

    def model_couplings(self):
        """The model's b (every line), as lists where the grid has them."""
        return self.b_nom if self.lines is None else self.lines.model()


@struct.dataclass
class GridState:
    delta: jax.Array  # (A,) rotor angles (rad)
    omega: jax.Array  # (A,) frequency deviations (rad/s)
    grid: Grid
    num_agents: jax.Array  # () int32
    t: jax.Array  # () int32
    disturbance: jax.Array  # (A, 2) the latest reconstructed w_t = x_t - f_nom(x_{t-1}, u_{t-1})
    # (A,) the DAI controller's state z (params.base_integral_gain): 0 at reset and in padded slots
    integral: jax.Array

    @property
    def agent_mask(self) -> jax.Array:
        return jnp.arange(self.delta.shape[-1]) < self.num_agents[..., None]


@struct.dataclass
class StepInfo:
    freq_dev: jax.Array  # (A,) |omega_i| (rad/s)
    control: jax.Array  # (A,) |u_i| (pu)
    error_norm: jax.Array  # () ||e_t||_2 over the active buses
    nonfinite_action: jax.Array  # (A,) bool, a NaN/inf action replaced by 0
    # (A,) int32 lines left out of the line lists (neighbour_capacity > 0), hence of the simulated
    # plant and its model; None with dense couplings
    line_overflow: jax.Array | None = None


# --------------------------------------------------------------------------------------------
# physics


def _float():
    return jnp.zeros(()).dtype  # float32, or float64 under jax_enable_x64


def line_flows(delta: jax.Array, b) -> jax.Array:
    """``sum_j b_ij sin(delta_i - delta_j)`` as two mat-vecs, sin(a - b) = sin a cos b - cos a sin b;
    with ``b`` as ``Couplings``, the same sums over each bus's lists (``O(A K)``)."""
    s, c = jnp.sin(delta), jnp.cos(delta)
    if isinstance(b, Couplings):
        j = jnp.maximum(b.index, 0)
        return s * jnp.sum(b.b * c[j], axis=-1) - c * jnp.sum(b.b * s[j], axis=-1)
    return s * (b @ c) - c * (b @ s)


def swing(delta, omega, u, b, inertia, damping, power):
    """The continuous-time right-hand side ``(d delta/dt, d omega/dt)``."""
    return omega, (power - damping * omega - line_flows(delta, b) + u) / inertia


def physics(delta, omega, u, b, inertia, damping, power, dt, substeps: int):
    """f: the state after one control interval ``dt`` with u held, by ``substeps`` RK4 steps."""
    h = dt / substeps

    def rk4(_, x):
        d, w = x
        k1 = swing(d, w, u, b, inertia, damping, power)
        k2 = swing(d + 0.5 * h * k1[0], w + 0.5 * h * k1[1], u, b, inertia, damping, power)
        k3 = swing(d + 0.5 * h * k2[0], w + 0.5 * h * k2[1], u, b, inertia, damping, power)
        k4 = swing(d + h * k3[0], w + h * k3[1], u, b, inertia, damping, power)
        return (
            d + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
            w + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]),
        )

    return jax.lax.fori_loop(0, substeps, rk4, (delta, omega))


def nominal_constants(grid: Grid, params: PowerGridParams, mask):
    """The model's (b, M, D): every line (the plant's, with ``breaker_telemetry``), and the plant's M
    and D times the nominal scales."""
    inertia = jnp.where(mask, grid.inertia * params.nominal_inertia_scale, 1.0)
    b = grid.plant_couplings() if params.breaker_telemetry else grid.model_couplings()
    return b, inertia, grid.damping * params.nominal_damping_scale


def model_equilibrium(grid: Grid, params: PowerGridParams) -> jax.Array:
    """The model's equilibrium angles: ``delta*``, or the plant's after its trips with ``breaker_telemetry``."""
    return grid.delta_eq if params.breaker_telemetry else grid.delta_star


def droop_gains(grid: Grid, params: PowerGridParams, mask) -> jax.Array:
    """``k_i = droop * M_i`` (plant ratings), zero in padded slots."""
    return droop_gains_of(grid.inertia, params, mask)


def droop_gains_of(inertia, params: PowerGridParams, mask) -> jax.Array:
    return jnp.where(mask, params.droop * inertia, 0.0)


def plant_power(grid: Grid, t) -> jax.Array:
    """The plant's injections ``P`` over the interval that starts at step ``t``: the power step acts
    from ``grid.step_time`` on."""
    return grid.power + jnp.where(t >= grid.step_time, grid.power_step, 0.0)


def plant_step(state: GridState, u, params: PowerGridParams):
    g = state.grid
    power = plant_power(g, state.t)
    d, w = physics(
        state.delta, state.omega, u, g.plant_couplings(), g.inertia, g.damping, power, params.dt, params.substeps
    )
    m = state.agent_mask
    return jnp.where(m, d, 0.0), jnp.where(m, w, 0.0)


def nominal_step(state: GridState, u, params: PowerGridParams):
    m = state.agent_mask
    b, inertia, damping = nominal_constants(state.grid, params, m)
    d, w = physics(state.delta, state.omega, u, b, inertia, damping, state.grid.power, params.dt, params.substeps)
    return jnp.where(m, d, 0.0), jnp.where(m, w, 0.0)


def coi_error(delta, delta_ref, inertia, mask):
    """``delta_i - delta_COI - (delta_ref,i - delta_ref,COI)``: the angle error about the centre of
    inertia (M-weighted mean), zero in padded slots."""
    x = jnp.where(mask, delta - delta_ref, 0.0)
    m = jnp.where(mask, inertia, 0.0)
    return jnp.where(mask, x - (m * x).sum() / m.sum(), 0.0)


def error_state(state: GridState) -> jax.Array:
    """``(A, 2)`` ``[angle error about the centre of inertia, omega - omega_eq]`` about the plant's
    equilibrium under droop (the coordinates in which Corollary 1's convergence holds): after a
    sustained power step has acted (``t > step_time``) the plant's new one, at which droop leaves the
    common frequency ``omega_after``; zero in padded slots."""
    m, g = state.agent_mask, state.grid
    after = state.t > g.step_time
    e = coi_error(state.delta, jnp.where(after, g.delta_after, g.delta_eq), g.inertia, m)
    omega = state.omega - jnp.where(after, g.omega_after, 0.0)
    return jnp.stack([e, jnp.where(m, omega, 0.0)], axis=-1)


def base_controller(state: GridState, params: PowerGridParams) -> jax.Array:
    """Droop, ``u_base,i = -k_i omega_i`` (A, 1), zero in padded slots (Assumption 1); with DAI
    (``base_integral_gain = k_I > 0``) ``-k_i (omega_i + k_I z_i)``."""
    signal = state.omega
    if params.has_integral:
        signal = signal + jnp.asarray(params.base_integral_gain, signal.dtype) * state.integral
    return (-droop_gains(state.grid, params, state.agent_mask) * signal)[:, None]


def integrate(state: GridState, params: PowerGridParams) -> jax.Array:
    """DAI's next state ``z + dt (omega - c (z_i - mean_{j ~ i} z_j))`` from the state before the step,
    the neighbours over the model's lines (forward Euler), zero in padded slots."""
    m = state.agent_mask
    z = state.integral
    lines = state.grid.lines
    if lines is None:
        a = ((state.grid.b_nom > 0) & m[:, None] & m[None, :]).astype(z.dtype)
        degree, total = a.sum(axis=1), a @ z
    else:
        j, a = lines.linked(m)
        a = a.astype(z.dtype)
        degree, total = a.sum(axis=1), jnp.sum(a * z[j], axis=1)
    # z_i - mean of its neighbours' z: the random-walk Laplacian, eigenvalues in [0, 2] on any graph
    disagreement = jnp.where(degree > 0, z - total / jnp.maximum(degree, 1.0), 0.0)
    z = z + params.dt * (state.omega - params.base_consensus_gain * disagreement)
    return jnp.where(m, z, 0.0)


def sample_disturbance(key, params: PowerGridParams, t, inertia) -> jax.Array:
    """The frequency jumps ``sigma N(0, 1) exp(-lambda t) / M_i`` (A,), t = 1, 2, ...: power
    impulses (load and renewable fluctuations, pu s) through each machine's inertia."""
    scale = params.disturbance_std * jnp.exp(-params.disturbance_decay * jnp.asarray(t, _float()))
    return scale * slot_normal(key, inertia.shape[0]) / inertia


# --------------------------------------------------------------------------------------------
# grids


def _pairwise_dist(pos):
    dx = pos[:, 0][:, None] - pos[:, 0][None, :]
    dy = pos[:, 1][:, None] - pos[:, 1][None, :]
    return jnp.sqrt(dx * dx + dy * dy)


# Padding invariance of the draws: an N-bus episode is the same in A or in A' > A slots (the same
# grid, noise and faults). Per-slot numbers are one draw of shape (A, ...), whose first N rows do
# not depend on A (JAX's partitionable threefry, the default, counts each element on its own);
# pair (i, j)'s number is element j of row i's draw from ``fold_in(key, i)``.


def slot_uniform(key, a: int, shape=(), lo=0.0, hi=1.0) -> jax.Array:
    """``(a, *shape)`` uniform draws; slot i's do not depend on a."""
    return jax.random.uniform(key, (a, *shape), _float(), lo, hi)


def slot_normal(key, a: int, shape=()) -> jax.Array:
    """``(a, *shape)`` standard normal draws; slot i's do not depend on a."""
    return jax.random.normal(key, (a, *shape), _float())


def pair_uniform(key, a: int, shape=(), lo=0.0, hi=1.0) -> jax.Array:
    """``(a, a, *shape)`` uniform draws; pair (i, j)'s do not depend on a."""
    return jax.vmap(lambda i: slot_uniform(jax.random.fold_in(key, i), a, shape, lo, hi))(jnp.arange(a))


def _normal(u):
    """Standard normal from uniform [0, 1) draws (the inverse CDF, as jax.random.normal does)."""
    lo = jnp.nextafter(jnp.asarray(-1.0, u.dtype), jnp.asarray(0.0, u.dtype))
    return jnp.sqrt(2.0).astype(u.dtype) * jax.lax.erf_inv(jnp.maximum(2.0 * u - 1.0, lo))


def spanning_tree(weights: jax.Array, lines: jax.Array, mask: jax.Array) -> jax.Array:
    """``(A, A)`` bool: a minimum spanning tree of the active buses over ``lines`` (Prim's algorithm
    in A - 1 fixed steps; slot 0 is always active). On a disconnected grid it spans slot 0's part."""
    a = mask.shape[0]
    w = jnp.where(lines & mask[:, None] & mask[None, :] & ~jnp.eye(a, dtype=bool), weights, jnp.inf)

    def body(_, c):
        in_tree, best, parent, tree = c
        cand = jnp.where(in_tree | ~mask, jnp.inf, best)
        j = jnp.argmin(cand)
        ok = jnp.isfinite(cand[j])
        p = parent[j]
        tree = tree.at[j, p].set(tree[j, p] | ok).at[p, j].set(tree[p, j] | ok)
        in_tree = in_tree.at[j].set(in_tree[j] | ok)
        better = ok & (w[j] < best)
        return in_tree, jnp.where(better, w[j], best), jnp.where(better, j.astype(jnp.int32), parent), tree

    init = (jnp.arange(a) == 0, w[0], jnp.zeros((a,), jnp.int32), jnp.zeros((a, a), bool))
    return jax.lax.fori_loop(0, a - 1, body, init)[3]


def sample_synthetic(key, params: PowerGridParams, n) -> dict:
    """A random connected grid of ``n`` active buses (the module docstring's recipe)."""
    a = params.max_agents
    mask = jnp.arange(a) < n
    pair = mask[:, None] & mask[None, :] & ~jnp.eye(a, dtype=bool)
    k_slot, k_pair = jax.random.split(key)
    u = slot_uniform(k_slot, a, (5,))  # one draw per bus (compiles once): position, M, D, delta*
    side = jnp.sqrt(jnp.asarray(n, _float()))
    pos = jnp.where(mask[:, None], u[:, :2] * side, 0.0)
    dist = _pairwise_dist(pos)
    tree = spanning_tree(dist, jnp.ones((a, a), bool), mask)
    v = pair_uniform(k_pair, a, (2,))  # one draw per pair: the extra line's coin, b
    coin, frac = links.symmetrize(v[..., 0]), links.symmetrize(v[..., 1])
    extra = (dist < params.extra_line_radius) & (coin < params.extra_line_prob)
    lines = (tree | extra) & pair

    def between(x, bounds):
        return bounds[0] + (bounds[1] - bounds[0]) * x

    b = jnp.where(lines, between(frac, params.susceptance_range), 0.0)
    inertia = jnp.where(mask, between(u[:, 2], params.inertia_range), 1.0)
    damping = jnp.where(mask, between(u[:, 3], params.damping_range), 0.0)
    delta = coi_error(params.delta_star_std * _normal(u[:, 4]), 0.0, inertia, mask)
    return {"b": b, "inertia": inertia, "damping": damping, "delta": delta, "positions": pos}


def fixed_grid(params: PowerGridParams) -> dict:
    """An ieee39/explicit grid padded to ``max_agents`` slots."""
    f = _fixed_arrays(params)
    n, a = f["b"].shape[0], params.max_agents
    damping = params.ieee39_damping * f["inertia"] if params.instance == "ieee39" else f["damping"]

    def pad(x, value=0.0):
        return np.pad(x, [(0, a - n)] + [(0, 0)] * (x.ndim - 1), constant_values=value)

    b = np.pad(f["b"], ((0, a - n), (0, a - n)))
    out = {"b": b, "inertia": pad(f["inertia"], 1.0), "delta": pad(f["delta"]), "positions": pad(f["positions"])}
    out = {k: jnp.asarray(v, _float()) for k, v in out.items()}
    out["damping"] = jnp.pad(jnp.asarray(damping, _float()), (0, a - n))  # may be traced (ieee39_damping)
    return out


def power_steps(key, params: PowerGridParams, power, mask):
    """``(dP (A,), t ())``: the sustained power change of the episode's plant and the step it acts
    from: ``power_step`` pu at one active bus, its sign drawn (load or generation), and with
    ``generator_trip`` the loss of one random generator's ``P_i > 0``, from a step drawn uniformly in
    ``step_window``; ``(0, NEVER)`` without either."""
    a = mask.shape[0]
    if not params.power_step_on:
        return jnp.zeros((a,), power.dtype), jnp.asarray(NEVER, jnp.int32)
    k_bus, k_sign, k_time, k_gen = jax.random.split(key, 4)
    u = jax.random.uniform(k_bus, (a,))
    bus = jnp.argmax(jnp.where(mask, u, -1.0))  # uniform among the active buses
    sign = jnp.where(jax.random.uniform(k_sign) < 0.5, -1.0, 1.0)
    dp = params.power_step * sign * (jnp.arange(a) == bus)
    if params.generator_trip:
        gen = mask & (power > 0)
        j = jnp.argmax(jnp.where(gen, jax.random.uniform(k_gen, (a,)), -1.0))
        dp = dp - jnp.where(gen.any() & (jnp.arange(a) == j), power, 0.0)
    first, last = params.step_window
    t = jax.random.randint(k_time, (), first, last + 1, jnp.int32)
    return jnp.where(mask, dp, 0.0).astype(power.dtype), t


def trip_lines(key, b, mask, num_trips: int):
    """``(b_plant, tripped)``: ``num_trips`` lines lost, drawn uniformly among those off a random
    spanning tree (so the grid stays connected; every line on a cycle can be drawn)."""
    a = mask.shape[0]
    v = pair_uniform(key, a, (2,))  # the random tree's weights, the trips' scores
    lines = b > 0
    tree = spanning_tree(links.symmetrize(v[..., 0]), lines, mask)
    cand = lines & ~tree & jnp.triu(jnp.ones((a, a), bool), 1)
    score = jnp.where(cand, v[..., 1], -jnp.inf).reshape(-1)
    val, idx = jax.lax.top_k(score, min(num_trips, a * a))  # -inf scores (no candidate left) trip nothing
    hit = jnp.zeros((a * a,), bool).at[idx].set(jnp.isfinite(val)).reshape(a, a)
    tripped = hit | hit.T
    return jnp.where(tripped, 0.0, b), tripped


def solve_equilibrium(b, power, delta0, mask, iterations: int = NEWTON_ITERATIONS):
    """The angles with ``sum_j b_ij sin(delta_i - delta_j) = P_i`` near ``delta0`` (Newton's method;
    the common mode fixed by the rank-one term ``1 1^T``), and the final max residual."""
    ones = mask.astype(b.dtype)

    def residual(d):
        return jnp.where(mask, power - line_flows(d, b), 0.0)

    def body(_, d):
        c = b * jnp.cos(d[:, None] - d[None, :])
        jac = jnp.diag(c.sum(axis=1)) - c + jnp.outer(ones, ones) + jnp.diag(1.0 - ones)
        return d + jnp.where(mask, jnp.linalg.solve(jac, residual(d)), 0.0)

    d = jax.lax.fori_loop(0, iterations, body, jnp.where(mask, delta0, 0.0))
    return d, jnp.abs(residual(d)).max()


def make_grid(key, params: PowerGridParams, n) -> Grid:
    """The episode's grid: sampled (synthetic) or fixed, then the plant's line trips."""
    k_grid, k_trip = jax.random.split(key)
    mask = jnp.arange(params.max_agents) < n
    f = sample_synthetic(k_grid, params, n) if params.instance == "synthetic" else fixed_grid(params)
    b, delta = f["b"], f["delta"]
    power = jnp.where(mask, line_flows(delta, b), 0.0)
    if params.num_line_trips:
        b_plant, tripped = trip_lines(k_trip, b, mask, params.num_line_trips)
        delta_eq, res = solve_equilibrium(b_plant, power, delta, mask)
    else:
        b_plant, tripped = b, jnp.zeros(b.shape, bool)
        delta_eq, res = delta, jnp.zeros((), b.dtype)
    dp, t_step = power_steps(jax.random.fold_in(key, STEP_SALT), params, power, mask)
    if params.power_step_on:
        # droop shares the step through k + D at the offset sum dP / sum (k + D); DAI through k, at 0
        droop = droop_gains_of(f["inertia"], params, mask)
        share = droop if params.has_integral else jnp.where(mask, f["damping"] + droop, 0.0)
        offset = dp.sum() / share.sum()
        omega_after = jnp.zeros((), b.dtype) if params.has_integral else offset
        delta_after, res_after = solve_equilibrium(b_plant, power + dp - share * offset, delta_eq, mask)
        res = jnp.maximum(res, res_after)
    else:
        delta_after, omega_after = delta_eq, jnp.zeros((), b.dtype)
    lines = line_lists(b_plant, b, params.neighbour_capacity) if params.neighbour_capacity else None
    return Grid(
        b=b_plant,
        b_nom=b,
        inertia=f["inertia"],
        damping=f["damping"],
        power=power,
        delta_star=delta,
        delta_eq=delta_eq,
        positions=f["positions"],
        tripped=tripped,
        eq_residual=res,
        power_step=dp,
        step_time=t_step,
        delta_after=delta_after,
        omega_after=omega_after,
        lines=lines,
    )


# --------------------------------------------------------------------------------------------
# graphs and observations


def lists_only(params: PowerGridParams) -> bool:
    """Static: whether the observation carries G_c as the line lists alone (``neighbour_capacity >
    0``, G_c the lines, no dropped links); otherwise the dense ``(A, A)`` graph is built, and with
    ``neighbour_capacity > 0`` the lists are read off it."""
    drop = params.link_drop_prob
    no_drops = is_concrete(drop) and np.ndim(drop) == 0 and float(drop) == 0
    return bool(params.neighbour_capacity) and params.comm_graph == "lines" and no_drops


def communication_graph(grid: Grid, params: PowerGridParams, mask, key=None) -> jax.Array:
    """G_c ``(A, A)`` bool: the model's lines, or the buses within ``comm_radius``, between distinct
    active buses, minus the links dropped this step."""
    a = mask.shape[0]
    pair = mask[:, None] & mask[None, :] & ~jnp.eye(a, dtype=bool)
    if params.comm_graph == "lines":
        adj = (grid.b_nom > 0) & pair
    else:
        adj = (_pairwise_dist(grid.positions) < params.comm_radius) & pair
    return links.drop_links(adj, key, params.link_drop_prob, params.link_drop_symmetric, uniform=pair_uniform)


def observe(state: GridState, params: PowerGridParams, key=None) -> GraphObs:
    """The policy's view: nodes are the buses (E = A), features in the model's constants.

    ``nodes = [angle error, omega, power imbalance, P, M, D, k]`` (angle error about the model's
    equilibrium and centre of inertia; imbalance ``P_i - sum_j b_ij sin(delta_i - delta_j)`` over
    the plant's lines, as a bus measures it), ``frame = [angle error, 0, ...]`` so that a message
    ``j -> i`` reads the relative angle error ``e_j - e_i``; ``agent_obs`` the node features without
    the angle error (an absolute angle says nothing); ``edges = [b_ij, b_ij cos(delta*_i - delta*_j)]``
    (the model's coupling and its linearised stiffness) on G_c, 0 elsewhere.
    """
    m = state.agent_mask
    g = state.grid
    b_nom, inertia, damping = nominal_constants(g, params, m)
    k = droop_gains(g, params, m)
    star = model_equilibrium(g, params)
    ang = coi_error(state.delta, star, inertia, m)
    imbalance = g.power - line_flows(state.delta, g.plant_couplings())
    own = jnp.stack([state.omega, imbalance, g.power, inertia, damping, k], axis=-1)
    own = jnp.where(m[:, None], own, 0.0)
    nodes = jnp.concatenate([ang[:, None], own], axis=-1)
    a = params.max_agents
    if lists_only(params):  # G_c is the model's lines: their lists, and no (A, A) graph
        adj = edges = None
        j, valid = g.lines.linked(m)
        b_edge = jnp.where(valid, b_nom.b, 0.0)
        stiffness = b_edge * jnp.cos(star[:, None] - star[j])
        neighbours = Neighbours(
            index=jnp.where(valid, g.lines.index, -1),
            valid=valid,
            edges=jnp.stack([b_edge, stiffness], axis=-1),
            overflow=jnp.where(m, g.lines.overflow, 0),
        )
    else:
        adj = communication_graph(g, params, m, key)
        b_dense = g.b if params.breaker_telemetry else g.b_nom  # nominal_constants' b, dense
        stiffness = b_dense * jnp.cos(star[:, None] - star[None, :])
        edges = jnp.where(adj[..., None], jnp.stack([b_dense, stiffness], axis=-1), 0.0)
        neighbours = None
        if params.neighbour_capacity:
            neighbours = from_adjacency(adj, edges, params.neighbour_capacity)
    return GraphObs(
        neighbours=neighbours,
        agent_obs=own,
        nodes=nodes,
        node_type=jnp.zeros((a,), jnp.int32),
        node_mask=m,
        adj=adj,
        edges=edges,
        frame=jnp.concatenate([ang[:, None], jnp.zeros((a, NODE_DIM - 1), ang.dtype)], -1),
        agent_node=jnp.arange(a, dtype=jnp.int32),
        agent_mask=m,
        disturbance=state.disturbance,
        u_base=base_controller(state, params),
        t=state.t,
    )


# --------------------------------------------------------------------------------------------
# reset and step


def _num_agents(num_agents, params: PowerGridParams):
    size = params.fixed_size
    if size is None:
        return check_num_agents(num_agents, params.max_agents)
    if is_concrete(num_agents) and int(np.asarray(num_agents)) != size:
        raise ValueError(
            f"num_agents must be {size} for instance={params.instance!r} (its buses), got {int(np.asarray(num_agents))}"
        )
    return jnp.asarray(size, jnp.int32)  # a traced value cannot be checked; the grid sets it


def initial_angle_deviation(grid: Grid, params: PowerGridParams, mask, d0) -> jax.Array:
    """``w_0``'s angle part, ``delta_0 - delta*`` of the model: ``d0`` itself, or, with
    ``breaker_telemetry``, the start's deviation from the plant's equilibrium after its trips."""
    if not params.breaker_telemetry:
        return d0
    return jnp.where(mask, grid.delta_star + d0 - grid.delta_eq, 0.0)


def reset(key: jax.Array, params: PowerGridParams, num_agents) -> tuple[GraphObs, GridState]:
    """``obs, state``: the equilibrium of a (sampled or fixed) grid plus the initial deviation
    ``w_0 = x_0 - x*``: angles ``init_angle_std`` with zero centre of inertia, frequencies
    ``init_impulse_std / M_i`` (a power impulse through each machine's inertia)."""
    n = _num_agents(num_agents, params)
    k_grid, k_init = jax.random.split(key)
    grid = make_grid(k_grid, params, n)
    a = params.max_agents
    m = jnp.arange(a) < n
    z = slot_normal(k_init, a, (2,))
    d0 = coi_error(params.init_angle_std * z[:, 0], 0.0, grid.inertia, m)
    w0 = jnp.where(m, params.init_impulse_std * z[:, 1] / grid.inertia, 0.0)
    state = GridState(
        delta=jnp.where(m, grid.delta_star + d0, 0.0),
        omega=w0,
        grid=grid,
        num_agents=n,
        t=jnp.zeros((), jnp.int32),
        disturbance=jnp.stack([initial_angle_deviation(grid, params, m, d0), w0], axis=-1),
        integral=jnp.zeros((a,), w0.dtype),
    )
    return observe(state, params, links.graph_key(key, params.link_drop_prob)), state


def reward(state: GridState, u, params: PowerGridParams) -> jax.Array:
    """``-(q_freq omega^2 + q_angle e_delta^2 + q_control u^2)`` per bus, zero in padded slots."""
    e = error_state(state)
    r = -(params.q_freq * e[:, 1] ** 2 + params.q_angle * e[:, 0] ** 2 + params.q_control * u**2)
    return jnp.where(state.agent_mask, r, 0.0)


def step(key: jax.Array, state: GridState, action: jax.Array, params: PowerGridParams, disturbance=None):
    """``obs, state, reward (A,), done, info``: ``x_t = f(x_{t-1}, u_{t-1}) + w_t`` (paper, eq. 1).

    ``action (A, 1)`` is the applied power u (the base controller's share included); a NaN/inf
    action applies no power and is flagged. ``disturbance`` ``None`` samples the decaying process
    from ``key``; an ``(A, 2)`` array ``[w_delta, w_omega]`` is injected exactly. ``key`` also draws
    the dropped links (``link_key``): pass a fresh key at every step.
    """
    a = params.max_agents
    action = jnp.asarray(action)
    if action.shape != (a, ACTION_DIM):
        raise ValueError(f"action must have shape (max_agents, 1) = ({a}, 1), got {action.shape}")
    m = state.agent_mask
    u = action[:, 0].astype(state.omega.dtype)
    nonfinite = ~jnp.isfinite(u)
    u = jnp.where(nonfinite | ~m, 0.0, u)
    t = state.t + 1
    if disturbance is None:
        w = jnp.stack([jnp.zeros((a,), _float()), sample_disturbance(key, params, t, state.grid.inertia)], -1)
    else:
        w = jnp.asarray(disturbance, state.omega.dtype)
        if w.shape != (a, DISTURBANCE_DIM):
            raise ValueError(f"disturbance must have shape ({a}, {DISTURBANCE_DIM}), got {w.shape}")
    w = jnp.where(m[:, None], w, 0.0)
    d, om = plant_step(state, u, params)
    d, om = d + w[:, 0], om + w[:, 1]
    if params.nominal_is_plant:
        observed = w  # x_t - f_nom(x_{t-1}, u_{t-1}) is exactly the injected noise
    else:
        dn, omn = nominal_step(state, u, params)
        observed = jnp.where(m[:, None], jnp.stack([d - dn, om - omn], axis=-1), 0.0)
    new = state.replace(delta=d, omega=om, t=t, disturbance=observed)
    if params.has_integral:  # the controller's state, known exactly: no residual
        new = new.replace(integral=integrate(state, params))
    r = reward(new, u, params)
    info = StepInfo(
        freq_dev=jnp.abs(om),
        control=jnp.abs(u),
        error_norm=jnp.linalg.norm(error_state(new)),
        nonfinite_action=nonfinite & m,
        line_overflow=None if new.grid.lines is None else jnp.where(m, new.grid.lines.overflow, 0),
    )
    done = t >= params.episode_length
    return observe(new, params, links.graph_key(key, params.link_drop_prob)), new, r, done, info


# --------------------------------------------------------------------------------------------
# the LQR reference


def _error_map(grid: Grid, params: PowerGridParams, mask):
    """The model's one-step map in error coordinates, ``(e (A, 2), u (A,)) -> e'``."""
    b, inertia, damping = nominal_constants(grid, params, mask)
    star = model_equilibrium(grid, params)

    def g(e, u):
        d = star + e[:, 0]
        d1, w1 = physics(d, e[:, 1], u, b, inertia, damping, grid.power, params.dt, params.substeps)
        e1 = coi_error(d1, star, inertia, mask)
        return jnp.stack([e1, jnp.where(mask, w1, 0.0)], axis=-1)

    return g


def lqr_problem(state: GridState, params: PowerGridParams, discount=1.0):
    """``(A, B, Q, R)`` of the linearised grid: the Jacobians (jax.jacfwd) of the model's one-step
    map at the equilibrium in the error coordinates ``e`` flattened bus-major (``e.reshape(-1)``),
    times sqrt(discount), and the reward's cost. The common angle mode is an eigenvalue 0 here (the
    coordinates remove it), padded slots are zero rows: (A, B) stabilisable, (A, Q) detectable."""
    m = state.agent_mask
    a = params.max_agents
    g = _error_map(state.grid, params, m)
    e0, u0 = jnp.zeros((a, 2), _float()), jnp.zeros((a,), _float())
    s = jnp.sqrt(jnp.asarray(discount, _float()))
    big_a = jax.jacfwd(g, 0)(e0, u0).reshape(2 * a, 2 * a) * s
    big_b = jax.jacfwd(g, 1)(e0, u0).reshape(2 * a, a) * s
    q = jnp.where(m[:, None], jnp.stack([jnp.full((a,), params.q_angle), jnp.full((a,), params.q_freq)], -1), 0.0)
    return big_a, big_b, jnp.diag(q.reshape(-1).astype(_float())), params.q_control * jnp.eye(a, dtype=_float())


def solve_dare(a, b, q, r, iterations: int = 30):
    """The stabilising solution X of ``X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q`` by the
    structure-preserving doubling algorithm (quadratic convergence: after k steps the error is
    ~rho^(2^k), rho the closed loop's spectral radius), in a fixed number of iterations."""
    n = a.shape[0]
    eye = jnp.eye(n, dtype=a.dtype)

    def body(_, c):
        ak, gk, hk = c
        w = eye + gk @ hk
        v1, v2 = jnp.linalg.solve(w, ak), jnp.linalg.solve(w, gk)
        gk = gk + ak @ v2 @ ak.T
        hk = hk + ak.T @ hk @ v1
        return ak @ v1, 0.5 * (gk + gk.T), 0.5 * (hk + hk.T)

    g0 = b @ jnp.linalg.solve(r, b.T)
    return jax.lax.fori_loop(0, iterations, body, (a, 0.5 * (g0 + g0.T), q))[2]


def lqr_gain(state: GridState, params: PowerGridParams, discount=1.0, iterations: int = 30) -> jax.Array:
    """``K (A, A, 2)``: the centralized discrete-time LQR of the linearised grid for the reward's
    quadratic cost, ``u_i = -sum_j K[i, j] . e_j`` (``lqr_action``); zero for padded slots."""
    if is_concrete(params.q_control) and float(np.asarray(params.q_control)) <= 0:
        raise ValueError(f"PowerGridParams.q_control must be > 0 for the LQR (its R), got {params.q_control!r}")
    big_a, big_b, q, r = lqr_problem(state, params, discount)
    x = solve_dare(big_a, big_b, q, r, iterations)
    k = jnp.linalg.solve(r + big_b.T @ x @ big_b, big_b.T @ x @ big_a)
    a = params.max_agents
    return jnp.where(state.agent_mask[:, None, None], k.reshape(a, a, 2), 0.0)


def lqr_action(state: GridState, params: PowerGridParams, gain: jax.Array) -> jax.Array:
    """``u = -K e`` (A, 1), e the error about the *model's* equilibrium (what a controller knows)."""
    m = state.agent_mask
    _, inertia, _ = nominal_constants(state.grid, params, m)
    star = model_equilibrium(state.grid, params)
    e = jnp.stack([coi_error(state.delta, star, inertia, m), jnp.where(m, state.omega, 0.0)], -1)
    return -jnp.einsum("ijk,jk->i", gain, e)[:, None]


# --------------------------------------------------------------------------------------------
# the system


class PowerGrid(NetworkSystem):
    """Power-grid frequency control behind the protocol of ``envs.system``."""

    name = "power_grid"
    params_class = PowerGridParams
    curve_metrics = ("max_freq_dev_hz", "final_error_norm")

    def spec(self, params: PowerGridParams) -> SystemSpec:
        return SystemSpec(
            action_dim=ACTION_DIM,
            obs_dim=OBS_DIM,
            node_dim=NODE_DIM,
            edge_dim=EDGE_DIM,
            disturbance_dim=DISTURBANCE_DIM,
            num_node_types=NUM_TYPES,
            max_agents=params.max_agents,
            num_nodes=params.max_agents,
            episode_length=params.episode_length,
        )

    def reset(self, key, params, num_agents):
        return reset(key, params, num_agents)

    def step(self, key, state, action, params):
        return step(key, state, action, params)

    def nominal_model(self, state, action, params):
        u = jnp.asarray(action)[:, 0].astype(state.omega.dtype)
        u = jnp.where(jnp.isfinite(u) & state.agent_mask, u, 0.0)
        d, w = nominal_step(state, u, params)
        new = state.replace(delta=d, omega=w, t=state.t + 1)
        if params.has_integral:  # the controller's state, updated as the plant's (``integrate``)
            new = new.replace(integral=integrate(state, params))
        return new

    def base_controller(self, state, params):
        return base_controller(state, params)

    def error_state(self, state, params):
        return error_state(state)

    def deviation(self, state, params):
        """``[delta - delta*, omega]`` about the model's equilibrium, in the absolute coordinates of
        the reconstructed disturbance (each bus's residual is local; the common mode is kept)."""
        m = state.agent_mask
        star = model_equilibrium(state.grid, params)
        return jnp.stack([jnp.where(m, state.delta - star, 0.0), jnp.where(m, state.omega, 0.0)], -1)

    def episode_metrics(self, info: StepInfo, num_agents) -> dict:
        n = jnp.asarray(num_agents, jnp.float32)
        steps = info.control.shape[0]
        return {
            "max_freq_dev_hz": info.freq_dev.max() / (2 * jnp.pi),
            "final_error_norm": info.error_norm[-1],
            "mean_abs_control": info.control.sum() / (n * steps),
            **(
                {}
                if info.line_overflow is None
                else {"line_overflow": jnp.max(jnp.sum(info.line_overflow, axis=-1)).astype(jnp.float32)}
            ),
        }

    def reference_controllers(self) -> dict[str, ReferenceController]:
        return {
            "lqr": ReferenceController(
                description="centralized LQR of the linearised grid (reads every bus's state)",
                setup=lambda fitted, start, params: lqr_gain(start, params),
                act=lambda gain, state, params: jnp.where(
                    state.agent_mask[:, None], lqr_action(state, params, gain), 0.0
                ),
            ),
            "monotone": ReferenceController(
                description="monotone per-bus controller (Cui et al. 2022), fitted on the scenario",
                fit=lambda key, params, num_agents: monotone.fit(self, key, params, num_agents)[0],
                setup=lambda fitted, start, params: fitted,
                act=lambda phi, state, params: monotone.act(self, phi, state, params),
            ),
        }

    lqr_gain = staticmethod(lqr_gain)
    lqr_action = staticmethod(lqr_action)

    def nominal_scenario(self, params):
        """No line trip, no power step or generator trip, the model's constants the plant's."""
        return params.replace(
            num_line_trips=0,
            power_step=0.0,
            generator_trip=False,
            breaker_telemetry=False,
            nominal_inertia_scale=1.0,
            nominal_damping_scale=1.0,
        )

    def draw_episode(self, states, params, num_agents, stem, title=""):
        """The frequencies of every bus over the episode: animated (``.gif``) and whole (``.png``)."""
        return [
            plot_episode(states, params, f"{stem}.gif", title=title),
            plot_episode(states, params, f"{stem}.png", title=title),
        ]


# --------------------------------------------------------------------------------------------
# drawing


def plot_episode(states: GridState, params: PowerGridParams, path: str | None = None, title: str = "", fps: int = 8):
    """Frequencies (Hz from 60) of every active bus over a recorded episode (``states`` with a
    leading time axis, t = 0 first). ``path`` ending in ``.gif`` animates the curves as they are
    drawn; any other path saves the figure; ``None`` returns it (matplotlib, imported here)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    omega = np.asarray(states.omega)
    n = int(np.asarray(states.num_agents).reshape(-1)[0])
    t = np.asarray(states.t).reshape(-1) * float(np.asarray(params.dt))
    f = omega[:, :n] / (2 * np.pi)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    lim = max(float(np.abs(f).max()), 1e-3) * 1.1
    cmap = plt.get_cmap("tab10")

    def draw(k):
        ax.clear()
        for i in range(n):
            ax.plot(t[: k + 1], f[: k + 1, i], color=cmap(i % 10), lw=1.0)
        ax.axhline(0.0, color="0.6", lw=0.5)
        ax.set_xlim(t[0], max(t[-1], t[0] + 1e-6))
        ax.set_ylim(-lim, lim)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("frequency deviation (Hz)")
        ax.set_title(title or f"{params.instance}, {n} buses")
        return ax.lines

    if path is not None and str(path).endswith(".gif"):
        anim = animation.FuncAnimation(fig, draw, frames=len(t), blit=False)
        anim.save(str(path), writer=animation.PillowWriter(fps=fps))
        plt.close(fig)
        return str(path)
    draw(len(t) - 1)
    fig.tight_layout()
    if path is not None:
        fig.savefig(str(path), dpi=120)
        plt.close(fig)
        return str(path)
    return fig


def save_gif(states: GridState, params: PowerGridParams, path: str, fps: int = 8, title: str = "") -> str:
    """``envs.render.save_gif``'s signature for the grid: the frequency plot, animated."""
    return plot_episode(states, params, path if str(path).endswith(".gif") else f"{path}.gif", title, fps)
