"""Linear Recurrent Unit and the stable SSM of the magnitude term (paper, Methodology).

``LRU`` is the diagonal complex Linear Recurrent Unit of Orvieto et al. (2023), acting node-wise
on the magnitude-GNN output ``z_t`` (paper: ``xi_{t+1} = Lambda xi_t + Gamma(Lambda) B z_t``):

    xi_t = Lambda xi_{t-1} + Gamma B z_t,        y_t = Re(C xi_t) + D z_t,      xi_{-1} = 0,

with ``Lambda = diag(lambda)``, ``lambda = exp(-exp(nu) + i exp(theta))`` so ``|lambda| < 1`` for
every parameter value, and the normalisation ``Gamma = diag(gamma)``, ``gamma = exp(gamma_log)``
learnable in log form, initialised at ``sqrt(1 - |lambda|^2)``. (We use Orvieto's indexing, in which
``xi_t`` already contains ``z_t``; the paper's ``xi_{t+1}`` is our ``xi_t``.)

``StableSSM`` is the magnitude operator before saturation (paper: ``LRU(z) = NN(Re(C xi) + D z) + F z``):

    SSM(z)_t = NN(y_t) + F z_t,    NN = Linear -> SiLU -> Linear -> ReLU -> Linear, all bias-free,

so ``SSM(0) = 0`` exactly, and ``ssm_gain_bound`` bounds its l2 gain (Corollary 1's ``gamma(LRU)``).

Each module splits into ``state_update`` (``xi_t`` from ``xi_{t-1}`` and ``z_t``: the only part with
memory, which the policy scans over time) and a memoryless readout (``LRU.output``,
``StableSSM.readout``) that runs on a whole sequence of states at once. The tests check this
against an independent sequence mode with ``jax.lax.associative_scan`` and episode-start resets
(``tests/helpers_reference.py``).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

# float32 rounds exp(-x) to 1 for x < ~6e-8; clamping the decay rate keeps |lambda| < 1 in floating
# point too, even for adversarial ``nu`` (|lambda| <= exp(-1e-6) ~ 1 - 1e-6).
MIN_DECAY = 1e-6


def nu_init(r_min: float, r_max: float):
    """``nu`` with ``|lambda|^2 ~ U[r_min^2, r_max^2]`` (Orvieto et al., Lemma 3.2)."""

    def init(key, shape, dtype=jnp.float32):
        u = jax.random.uniform(key, shape, dtype)
        mod_sq = u * (r_max**2 - r_min**2) + r_min**2
        return jnp.log(-0.5 * jnp.log(mod_sq))

    return init


def theta_init(max_phase: float):
    """``theta`` with phase ``exp(theta) ~ U(0, max_phase]``."""

    def init(key, shape, dtype=jnp.float32):
        u = jax.random.uniform(key, shape, dtype, minval=1e-6, maxval=1.0)
        return jnp.log(max_phase * u)

    return init


def lambda_from(nu: jax.Array, theta: jax.Array) -> jax.Array:
    """``lambda = exp(-exp(nu) + i exp(theta))`` (complex64), ``|lambda| = exp(-exp(nu)) < 1``."""
    decay = jnp.maximum(jnp.exp(nu), MIN_DECAY)
    return jnp.exp(jax.lax.complex(-decay, jnp.exp(theta)))


def lambda_modulus(nu: jax.Array) -> jax.Array:
    return jnp.exp(-jnp.maximum(jnp.exp(nu), MIN_DECAY))


class LRU(nn.Module):
    """Diagonal complex LRU (Orvieto et al., 2023), the recurrent core of the magnitude term.

    Attributes:
      state_dim: number of complex states ``N`` (64 in the paper's setup).
      out_dim: output size of ``y_t = Re(C xi_t) + D z_t``.
      r_min, r_max: initial ``|lambda|`` range (``|lambda|^2 ~ U[r_min^2, r_max^2]``).
      max_phase: initial phase range ``[0, max_phase]``.
    """

    state_dim: int = 64
    out_dim: int = 64
    r_min: float = 0.85
    r_max: float = 0.9
    max_phase: float = 2 * math.pi

    def setup(self):
        n = self.state_dim
        self.nu = self.param("nu", nu_init(self.r_min, self.r_max), (n,))
        self.theta = self.param("theta", theta_init(self.max_phase), (n,))
        # gamma = sqrt(1 - |lambda|^2) at initialisation, then free (log form).
        self.gamma_log = self.param(
            "gamma_log", lambda key, shape: jnp.log(jnp.sqrt(1.0 - lambda_modulus(self.nu) ** 2)), (n,)
        )

        # B (complex, N x in) and D (real, out x in) are stored as bias-free Dense kernels
        # (transposed: (in, N) and (in, out)) so the input size is inferred at init.
        # B ~ N(0, 1/(2 in)) per real/imaginary part, C ~ N(0, 1/N) per part, D ~ N(0, 1/in).
        b_init = nn.initializers.variance_scaling(0.5, "fan_in", "normal")
        self.B_re = nn.Dense(n, use_bias=False, kernel_init=b_init)
        self.B_im = nn.Dense(n, use_bias=False, kernel_init=b_init)
        self.C_re = self.param("C_re", nn.initializers.normal(1.0 / math.sqrt(n)), (self.out_dim, n))
        self.C_im = self.param("C_im", nn.initializers.normal(1.0 / math.sqrt(n)), (self.out_dim, n))
        self.D = nn.Dense(
            self.out_dim, use_bias=False, kernel_init=nn.initializers.variance_scaling(1.0, "fan_in", "normal")
        )

    def eigenvalues(self) -> jax.Array:
        return lambda_from(self.nu, self.theta)

    def _input(self, z):
        """``Gamma B z`` as complex64, z real (..., in_dim) -> (..., N)."""
        gamma = jnp.exp(self.gamma_log)
        return jax.lax.complex(self.B_re(z) * gamma, self.B_im(z) * gamma)

    def output(self, xi, z):
        """``y_t = Re(C xi_t) + D z_t`` (memoryless, so it can run on a whole sequence at once)."""
        return jnp.real(xi) @ self.C_re.T - jnp.imag(xi) @ self.C_im.T + self.D(z)

    def state_update(self, xi, z):
        """``xi_t = Lambda xi_{t-1} + Gamma B z_t``: the only part with memory."""
        return self.eigenvalues() * xi + self._input(z)

    def initial_state(self, batch_shape=()):
        return jnp.zeros(tuple(batch_shape) + (self.state_dim,), jnp.complex64)


class StableSSM(nn.Module):
    """``SSM(z) = NN(LRU(z)) + F z``: the finite-gain, zero-preserving magnitude operator.

    ``NN`` is bias-free ``Linear(hidden) -> SiLU -> Linear(hidden) -> ReLU -> Linear(out_dim)``,
    ``F`` a bias-free linear skip. ``|SiLU(x)| <= |x|``, ``|ReLU(x)| <= |x|``, so NN(0) = 0 and
    ``||NN(y)|| <= ||W_1|| ||W_2|| ||W_3|| ||y||``.
    """

    state_dim: int = 64
    lru_out: int = 64
    hidden: int = 64
    out_dim: int = 1
    r_min: float = 0.85
    r_max: float = 0.9
    max_phase: float = 2 * math.pi
    # the output layers' (NN's last and F's) initial std relative to LeCun's: SSM(z) is linear in
    # them, so the initial magnitude scales by exactly this factor (1: LeCun normal, flax's default)
    out_scale: float = 1.0

    def setup(self):
        self.lru = LRU(self.state_dim, self.lru_out, self.r_min, self.r_max, self.max_phase)
        self.nn1 = nn.Dense(self.hidden, use_bias=False)
        self.nn2 = nn.Dense(self.hidden, use_bias=False)
        out_init = nn.initializers.variance_scaling(self.out_scale**2, "fan_in", "truncated_normal")
        self.nn3 = nn.Dense(self.out_dim, use_bias=False, kernel_init=out_init)
        self.skip = nn.Dense(self.out_dim, use_bias=False, kernel_init=out_init)

    def state_update(self, xi, z):
        """The LRU state update (see ``LRU.state_update``)."""
        return self.lru.state_update(xi, z)

    def readout(self, xi, z):
        """``SSM(z)_t`` from the state ``xi_t`` and the input ``z_t`` (memoryless)."""
        h = nn.relu(self.nn2(nn.silu(self.nn1(self.lru.output(xi, z)))))
        return self.nn3(h) + self.skip(z)

    def initial_state(self, batch_shape=()):
        return jnp.zeros(tuple(batch_shape) + (self.state_dim,), jnp.complex64)


def lru_max_modulus(lru_params) -> jax.Array:
    """``max_k |lambda_k|``: the geometric decay rate of the free LRU state."""
    return jnp.max(lambda_modulus(lru_params["nu"]))


def lru_gain_bound(lru_params) -> jax.Array:
    """Upper bound on the l2 gain of ``z -> y = Re(C xi) + D z``.

    Mode k is a first-order filter ``xi^k_t = lambda_k xi^k_{t-1} + gamma_k (B z_t)_k`` with l2 gain
    ``gamma_k / (1 - |lambda_k|)`` (its l1 impulse-response norm). Hence ``||xi|| <= max_k
    gamma_k / (1 - |lambda_k|) ||B||_2 ||z||`` and ``||y|| <= ||Re(C xi)|| + ||D z|| <= (||C||_2
    max_k gamma_k/(1-|lambda_k|) ||B||_2 + ||D||_2) ||z||`` (B, C complex spectral norms).
    """
    mod = lambda_modulus(lru_params["nu"])
    gamma = jnp.exp(lru_params["gamma_log"])
    filt = jnp.max(gamma / (1.0 - mod))
    b = lru_params["B_re"]["kernel"] + 1j * lru_params["B_im"]["kernel"]  # B^T
    c = lru_params["C_re"] + 1j * lru_params["C_im"]
    return jnp.linalg.norm(c, 2) * filt * jnp.linalg.norm(b, 2) + jnp.linalg.norm(lru_params["D"]["kernel"], 2)


def nn_gain_bound(ssm_params) -> jax.Array:
    """``||W_1|| ||W_2|| ||W_3||``: gain bound of the bias-free NN (|SiLU(x)|, |ReLU(x)| <= |x|)."""
    n = lambda name: jnp.linalg.norm(ssm_params[name]["kernel"], 2)
    return n("nn1") * n("nn2") * n("nn3")


def ssm_gain_bound(ssm_params) -> jax.Array:
    """Upper bound on the l2 gain of ``StableSSM``: ``gamma(NN) gamma(LRU) + ||F||_2``."""
    return nn_gain_bound(ssm_params) * lru_gain_bound(ssm_params["lru"]) + jnp.linalg.norm(
        ssm_params["skip"]["kernel"], 2
    )


def top_eigenvalue_bound(gram: jax.Array, squarings: int = 4) -> jax.Array:
    """An upper bound on the largest eigenvalue of Hermitian PSD matrices ``gram (..., n, n)``:
    ``lambda_max <= trace(A^k)^(1/k)``, ``k = 2^squarings`` (``sum_i lambda_i^k >= lambda_max^k``), at
    most ``n^(1/k)`` times ``lambda_max`` (1.19 for n = 16, k = 16) and exact for rank one; ``A`` is
    first divided by its Frobenius norm so that its powers neither overflow nor vanish. Batched
    matrix products, far cheaper on a CPU than an eigendecomposition per matrix."""
    tiny = jnp.finfo(jnp.float32).tiny
    # |a|^2 as re^2 + im^2: smooth at 0, where |.| of a complex number has no gradient
    scale = jnp.sqrt(jnp.maximum(jnp.sum(jnp.real(gram) ** 2 + jnp.imag(gram) ** 2, axis=(-2, -1)), tiny))
    a = gram / scale[..., None, None]
    for _ in range(squarings):
        a = a @ a
        a = 0.5 * (a + jnp.conj(jnp.swapaxes(a, -1, -2)))  # keep it Hermitian through rounding
    trace = jnp.maximum(jnp.real(jnp.trace(a, axis1=-2, axis2=-1)), tiny)
    return scale * trace ** (1.0 / 2**squarings)


def _nearest_on_arc(lam, lo, hi):
    """``min_{w in [lo, hi]} |e^{iw} - lam|`` per interval (rows) and eigenvalue (columns)."""
    a = jnp.angle(lam)[None, :]
    lo, hi = lo[:, None], hi[:, None]
    candidates = [lo, hi] + [jnp.clip(a + shift, lo, hi) for shift in (-2 * math.pi, 0.0, 2 * math.pi)]
    return jnp.min(jnp.stack([jnp.abs(jnp.exp(1j * w) - lam[None, :]) for w in candidates]), axis=0)


def lru_hinf_bound(lru_params, pre=None, grid: int = 512) -> jax.Array:
    """Upper bound on the l2 gain (H-infinity norm) of ``z -> P y``, ``y = Re(C xi) + D z`` (``P = pre``,
    default the identity): far tighter than ``lru_gain_bound`` (docs/robustness.md, "A magnitude of
    prescribed gain").

    ``z`` is real, so ``Re(C xi) = (C xi + conj(C) conj(xi)) / 2`` and the transfer matrix on the
    unit circle is ``G(w) = (P C H(w) B + P conj(C) conj(H)(w) conj(B)) / 2 + P D`` with
    ``H(w) = diag(gamma_k / (1 - lambda_k e^{-iw}))``, ``conj(H)`` the same with ``conj(lambda_k)``; the l2
    gain of a stable real LTI map is ``max_{w in [0, pi]} ||G(w)||_2``. It is evaluated on ``grid``
    equispaced frequencies (``||G||_2^2`` bounded by ``top_eigenvalue_bound``). Between two of them,
    ``||G(w)||_2`` is Lipschitz with ``L_i = sum_k ||P c_k|| ||b_k|| gamma_k |lambda_k| (1 / r_ik^2 +
    1 / rbar_ik^2) / 2``, ``r_ik`` the distance from
    ``lambda_k`` (``rbar_ik``: from its conjugate) to the interval's arc of the unit circle
    (``|d/dw (1 - lambda e^{-iw})^{-1}| = |lambda| / |e^{iw} - lambda|^2``), so on interval i
    ``||G|| <= (||G(w_i)|| + ||G(w_{i+1})|| + L_i h) / 2``, ``h = pi / (grid - 1)``; the bound is the
    largest over the intervals.
    """
    lam = lambda_from(lru_params["nu"], lru_params["theta"])  # (N,)
    mod = jnp.abs(lam)
    gamma = jnp.exp(lru_params["gamma_log"])
    b = (lru_params["B_re"]["kernel"] + 1j * lru_params["B_im"]["kernel"]).T  # (N, in)
    c = lru_params["C_re"] + 1j * lru_params["C_im"]  # (out, N)
    d = lru_params["D"]["kernel"].T  # (out, in)
    if pre is not None:
        c, d = pre @ c, pre @ d
    omega = jnp.linspace(0.0, math.pi, grid)
    shift = jnp.exp(-1j * omega)[:, None]  # (K, 1)
    h = gamma / (1.0 - lam * shift)  # (K, N)
    h_conj = gamma / (1.0 - jnp.conj(lam) * shift)
    g = 0.5 * (jnp.einsum("on,kn,ni->koi", c, h, b) + jnp.einsum("on,kn,ni->koi", jnp.conj(c), h_conj, jnp.conj(b)))
    g = g + d
    gram = jnp.einsum("koi,koj->kij", jnp.conj(g), g)  # G^H G, (K, in, in)
    sigma = jnp.sqrt(top_eigenvalue_bound(gram))  # (K,)
    lo, hi = omega[:-1], omega[1:]
    weight = jnp.linalg.norm(c, axis=0) * jnp.linalg.norm(b, axis=1) * gamma * mod  # (N,)
    # the distances enter only the interpolation slack: no gradient through them (their clipped
    # angles make it ill-defined)
    arc = jax.lax.stop_gradient(lam)
    inv_sq = 1.0 / _nearest_on_arc(arc, lo, hi) ** 2 + 1.0 / _nearest_on_arc(jnp.conj(arc), lo, hi) ** 2
    slope = 0.5 * inv_sq @ weight  # (K - 1,)
    step = math.pi / (grid - 1)
    return jnp.max(0.5 * (sigma[:-1] + sigma[1:] + slope * step))


def ssm_hinf_gain_bound(ssm_params, grid: int = 512) -> jax.Array:
    """Upper bound on the l2 gain of ``StableSSM``: ``||W_3|| ||W_2|| gamma(W_1 LRU) + ||F||``, the LRU and
    the NN's first layer bounded together (``lru_hinf_bound`` with ``pre = W_1``)."""
    n = lambda name: jnp.linalg.norm(ssm_params[name]["kernel"], 2)
    first = lru_hinf_bound(ssm_params["lru"], pre=ssm_params["nn1"]["kernel"].T, grid=grid)
    return n("nn3") * n("nn2") * first + n("skip")


# max_x d/dx [x sigmoid(x)] = 1.09984 (at x = 2.3994): SiLU's Lipschitz constant, > 1, unlike its
# gain (|SiLU(x)| <= |x|); a bound on the *difference* of two outputs needs it
SILU_LIPSCHITZ = 1.0998394


def ssm_lipschitz_bound(ssm_params) -> jax.Array:
    """Upper bound on the incremental l2 gain of ``StableSSM``: ``||SSM(z) - SSM(z_hat)|| <= L ||z - z_hat||``.

    ``L = ||W_3|| ||W_2|| Lip(SiLU) ||W_1|| gamma(LRU) + ||F||`` (ReLU is 1-Lipschitz; the LRU is
    linear, so its gain is its incremental gain). This is the ``gamma(LRU)`` that Theorem 2 needs
    in front of ``||Phi(w) - Phi_hat(w)||``; ``ssm_gain_bound`` (no SiLU factor) serves for
    ``||SSM(z)||`` itself.
    """
    return SILU_LIPSCHITZ * nn_gain_bound(ssm_params) * lru_gain_bound(ssm_params["lru"]) + jnp.linalg.norm(
        ssm_params["skip"]["kernel"], 2
    )
