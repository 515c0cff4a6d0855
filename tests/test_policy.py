"""MAD-GNN policy: API, action construction, log-probabilities and their re-evaluation, recurrence
(step vs sequence, BPTT), padding and N-transfer, ablations and critics."""

import dataclasses
import functools

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import navigation as nav
from envs.navigation import EnvParams, reset, reset_to, step
from mad_gnn.distributions import (
    gaussian_entropy,
    log1m_tanh_sq,
    mad_action_entropy,
    mad_log_det_jacobian,
    mad_log_prob,
    reconstruct_direction,
)
from mad_gnn.policy import VARIANTS, PolicyConfig, make_policy, parameter_counts
from mad_gnn.variants import policy_parts
from tests.tiny import cut_to, fresh_params

# Tests run small programs: XLA's backend optimisation level 0 halves compile time.
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

ENV = EnvParams(max_agents=4, num_obstacles=2, episode_length=10)
T = 24  # rollouts cross two episode boundaries (t = 10, 20)
N_ENVS = 3


def tree_stack(xs, axis=0):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a, axis), *xs)


def make_rollout(policy, env, num_agents, horizon=T, deterministic=False, disturbance_scale=1.0):
    """Jitted rollout of one environment with automatic resets; returns (obs_seq, records, states)."""

    def run(params, key):
        k0, key = jax.random.split(key)
        obs, state = reset(k0, env, num_agents)

        def body(c, k):
            state, obs, carry = c
            k_act, k_env, k_reset = jax.random.split(k, 3)
            carry, rec = policy.act(params, carry, obs, k_act, deterministic)
            w = (
                env.disturbance_std
                * disturbance_scale
                * jnp.exp(-env.disturbance_decay * (state.t + 1.0))
                * jax.random.normal(k_env, (env.max_agents, 4))
            )
            obs2, state2, _, done, *_ = step(k_env, state, rec.action, env, disturbance=w)
            fresh_obs, fresh_state = reset(k_reset, env, num_agents)
            pick = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(done, x, y), a, b)
            return (pick(fresh_state, state2), pick(fresh_obs, obs2), carry), (obs, rec)

        carry = policy.initial_carry()
        _, (obs_seq, recs) = jax.lax.scan(body, (state, obs, carry), jax.random.split(key, horizon))
        return obs_seq, recs

    return fast_jit(run)


ROLLOUT_VARIANTS = ("mad_gnn", "no_stability", "centralized_actor")  # mlp_critic has the mad_gnn actor


@pytest.fixture(scope="module")
def setups():
    """Per variant: policy, params, a rollout and jitted functions (compiled once per module)."""
    out = {}
    for variant in VARIANTS:
        policy = make_policy(PolicyConfig(variant=variant), nav.spec(ENV))
        if variant == "mlp_critic":  # the mad_gnn actor; only the (cheap) critic needs initialising
            obs0 = jax.tree_util.tree_map(lambda x: x[0], out["mad_gnn"]["obs"])
            critic = policy.critic_module.init(jax.random.PRNGKey(1), obs0)["params"]
            params = {"actor": out["mad_gnn"]["params"]["actor"], "critic": critic}
        elif variant == "centralized_actor":  # sized by the team: its own init
            params = fast_jit(policy.init)(jax.random.PRNGKey(0))
        else:  # policy.init(PRNGKey(0)), compiled once per worker
            params = fresh_params(policy.config, 0)
        s = dict(
            policy=policy,
            params=params,
            act=fast_jit(policy.act, static_argnames="deterministic"),
            evaluate=fast_jit(policy.evaluate_sequence),
            value=fast_jit(policy.value),
        )
        if variant in ROLLOUT_VARIANTS:
            s["rollout"] = make_rollout(policy, ENV, ENV.max_agents - 1)
            s["obs"], s["recs"] = s["rollout"](params, jax.random.PRNGKey(1))
        out[variant] = s
    out["mlp_critic"]["obs"] = out["mad_gnn"]["obs"]
    return out


# --------------------------------------------------------------------------------------------
# configuration and API


@pytest.mark.parametrize(
    "field,value",
    [
        ("variant", "informarl"),
        ("m_max", 0.0),
        ("kp", -1.0),
        ("eps", 0.0),
        ("lru_r_min", 0.95),
        ("gru_hidden", 0),
        ("actor_mlp", (64, 0)),
        ("direction_clip", 1.0),
        ("num_agents", 0),
    ],
)
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PolicyConfig(**{field: value})


def test_config_is_hashable():
    assert hash(PolicyConfig(actor_mlp=[32, 32])) == hash(PolicyConfig(actor_mlp=(32, 32)))


def test_record_shapes_and_action_construction(setups):
    for variant in ROLLOUT_VARIANTS:
        s = setups[variant]
        r, obs = s["recs"], s["obs"]
        a = ENV.max_agents
        assert r.action.shape == (T, a, 2) and r.log_prob.shape == (T, a) and r.magnitude.shape == (T, a)
        assert r.direction.shape == (T, a, 2) and r.u_base.shape == (T, a, 2) and r.entropy.shape == (T, a)
        mask = np.asarray(obs.agent_mask)
        assert np.isfinite(np.asarray(r.log_prob)).all()
        assert (np.asarray(r.action)[~mask] == 0).all() and (np.asarray(r.log_prob)[~mask] == 0).all()
        if variant == "no_stability":
            # u = y, unsquashed: two fusions of the same expression, equal to float32 rounding
            np.testing.assert_allclose(r.action, r.direction, rtol=1e-6, atol=0)
            assert np.abs(np.asarray(r.action)).max() > 1.5  # no tanh
            assert (np.asarray(r.u_base) == 0).all()
            continue
        np.testing.assert_allclose(r.action, r.u_base + r.magnitude[..., None] * r.direction, atol=1e-6)
        np.testing.assert_allclose(
            r.u_base, s["policy"].config.kp * obs.agent_obs[..., 4:6] * mask[..., None], atol=1e-7
        )
        assert (np.abs(np.asarray(r.direction)) <= 1).all()
        assert (np.asarray(r.magnitude) >= 0).all() and (np.asarray(r.magnitude) <= 2.0).all()


def test_initial_carry_shapes():
    pol = make_policy(PolicyConfig(), nav.spec(ENV))
    c = pol.initial_carry((2, 3))
    assert c.lru.shape == (2, 3, ENV.max_agents, 64) and c.lru.dtype == jnp.complex64
    assert c.gru.shape == (2, 3, ENV.max_agents, 64)
    assert (np.asarray(c.gru) == 0).all()


def test_parameter_counts_about_50k():
    counts = parameter_counts(nav.spec(EnvParams(max_agents=5, num_obstacles=3)))
    for variant, c in counts.items():
        assert 30_000 < c["actor"] < 70_000, (variant, c)
        assert c["total"] == c["actor"] + c["critic"]
    assert counts["mlp_critic"]["actor"] == counts["mad_gnn"]["actor"]
    assert counts["no_stability"]["actor"] == counts["mad_gnn"]["actor/direction"]


# --------------------------------------------------------------------------------------------
# log-probabilities


def test_log_prob_matches_distrax_change_of_variables():
    """log pi(u) for u = u_base + M tanh(y) against distrax's bijector log-determinants."""
    key = jax.random.PRNGKey(5)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    mu = jax.random.normal(k1, (6, 2))
    log_std = jnp.array([-0.3, 0.2])
    m = jax.random.uniform(k2, (6,), minval=0.05, maxval=2.0)
    u_base = jax.random.normal(k3, (6, 2))
    y = mu + jnp.exp(log_std) * jax.random.normal(k4, (6, 2))
    d = jnp.tanh(y)
    u = u_base + m[:, None] * d
    ours = mad_log_prob(mu, log_std, d, m, eps=1e-12)
    for i in range(6):
        bij = distrax.Chain([distrax.ScalarAffine(shift=u_base[i], scale=m[i]), distrax.Tanh()])
        dist = distrax.Transformed(distrax.MultivariateNormalDiag(mu[i], jnp.exp(log_std)), distrax.Block(bij, 1))
        np.testing.assert_allclose(ours[i], dist.log_prob(u[i]), rtol=2e-4, atol=2e-4)


def _sample_mad_actions(n, mean, log_std, m, u_base, seed=0):
    y = mean + np.exp(log_std) * np.random.default_rng(seed).normal(size=(n, 2))
    return u_base + m * np.tanh(y), np.tanh(y)


def test_sampled_log_prob_is_the_density_of_u_at_the_deployed_clip():
    """exp(log pi(u)) at the deployed direction clip against a histogram of 10^6 sampled actions
    u = u_base + M tanh(y): the change of variables is checked against the distribution itself,
    not against another formula. The Gaussian is wide enough that some samples saturate tanh."""
    clip = PolicyConfig().direction_clip
    mean, log_std, m, u_base = np.array([0.6, -1.1]), np.array([-0.1, 0.2]), 0.8, np.array([0.3, -0.2])
    u, _ = _sample_mad_actions(1_000_000, mean, log_std, m, u_base)
    counts, ex, ey = np.histogram2d(
        u[:, 0], u[:, 1], bins=30, range=[[u_base[0] - m, u_base[0] + m], [u_base[1] - m, u_base[1] + m]]
    )
    area = (ex[1] - ex[0]) * (ey[1] - ey[0])
    # the bin average of the density (a 10 x 10 midpoint grid in each bin: near |D| = 1 it is steep)
    sub = 10
    fx = ex[0] + (np.arange(30 * sub) + 0.5) * (ex[1] - ex[0]) / sub
    fy = ey[0] + (np.arange(30 * sub) + 0.5) * (ey[1] - ey[0]) / sub
    d = (np.stack(np.meshgrid(fx, fy, indexing="ij"), -1) - u_base) / m
    lp = mad_log_prob(
        jnp.asarray(mean, jnp.float32),
        jnp.asarray(log_std, jnp.float32),
        jnp.asarray(d.reshape(-1, 2), jnp.float32),
        jnp.full((d.size // 2,), m, jnp.float32),
        direction_clip=clip,
    )
    density = np.exp(np.asarray(lp, np.float64)).reshape(30, sub, 30, sub).mean((1, 3))
    hist = counts / (counts.sum() * area)
    well = counts > 1000  # relative counting noise (1 sigma) < 3.2%
    assert well.sum() > 200
    np.testing.assert_allclose(hist[well], density[well], rtol=0.15)
    assert np.median(np.abs(hist[well] / density[well] - 1)) < 0.03
    # and the density integrates to the probability of the histogram's support, 1
    assert abs((density * area).sum() - 1.0) < 0.02


def test_action_entropy_estimate_is_the_entropy_of_u():
    """The ``"action"`` entropy bonus (Gaussian entropy + log|det du/dy| at the sample) averages to
    the differential entropy of u, measured from a histogram of the samples; the Gaussian's
    entropy alone is off by the Jacobian term, which saturation makes large and negative."""
    clip = PolicyConfig().direction_clip
    mean, log_std, m = np.array([0.4, -1.5]), np.array([0.3, 0.1]), 0.6
    u, d = _sample_mad_actions(2_000_000, mean, log_std, m, np.zeros(2), seed=1)
    est = gaussian_entropy(jnp.asarray(log_std, jnp.float32), ()) + jnp.mean(
        mad_log_det_jacobian(jnp.asarray(d, jnp.float32), jnp.full((len(d),), m, jnp.float32), direction_clip=clip)
    )
    # u's components are independent (diagonal Gaussian, elementwise tanh): H(u) = sum of 1-D entropies
    hist_h = 0.0
    for k in range(2):
        c, e = np.histogram(u[:, k], bins=4000, range=(-m, m))
        p = c[c > 0] / c.sum()
        hist_h += -(p * np.log(p / (e[1] - e[0]))).sum()
    assert abs(float(est) - hist_h) < 0.03, (float(est), hist_h)
    assert float(gaussian_entropy(jnp.asarray(log_std), ())) - hist_h > 1.0  # the Jacobian term matters here


def _gauss_hermite_mean(f, mean, std, order=200):
    """``E f(y)`` for ``y ~ N(mean, std^2)`` by Gauss-Hermite quadrature (float64, near exact)."""
    x, w = np.polynomial.hermite_e.hermegauss(order)
    return float(np.sum(w * f(mean + std * x)) / np.sqrt(2 * np.pi))


def _log1m_tanh_sq_f64(y):
    a = np.abs(y)
    return 2 * (np.log(2) - a - np.log1p(np.exp(-2 * a)))


def test_reparameterised_action_entropy_is_unbiased_in_value_and_gradient():
    """``mad_action_entropy`` (the ``"action_reparam"`` bonus): its mean over the noise is H(u), and
    the mean of its gradient is the gradient of H(u). The reference is exact: H(u) is a sum of 1-D
    terms ``H(y_k) + log M + E log(1 - tanh^2 y_k)``, computed by quadrature in float64, and
    differentiated by central differences. The tolerance is 4 standard errors of the estimator's own
    per-sample gradients. The original's at-sample estimator (``"action"``) has the right value but
    a gradient in log M of ``m + 2 sum E[sinh^2 y]`` instead of ``m``, which is checked too."""
    mean, log_std, m_val = np.array([0.4, -1.5]), np.array([0.3, -0.2]), 0.6
    n = 400_000
    noise = jnp.asarray(np.random.default_rng(3).normal(size=(n, 2)), jnp.float32)

    def exact_h(mu, ls, mag):
        return sum(
            0.5 * np.log(2 * np.pi * np.e)
            + ls[k]
            + np.log(mag)
            + _gauss_hermite_mean(_log1m_tanh_sq_f64, mu[k], np.exp(ls[k]))
            for k in range(2)
        )

    def one(theta, eps):  # theta = (mean (2), log_std (2), log M); one noise draw eps (2,)
        return mad_action_entropy(theta[:2], theta[2:4], eps, jnp.exp(theta[4]), eps=0.0)

    theta = jnp.asarray(np.concatenate([mean, log_std, [np.log(m_val)]]), jnp.float32)
    est = jax.vmap(one, in_axes=(None, 0))(theta, noise)
    h = exact_h(mean, log_std, m_val)
    assert abs(float(est.mean()) - h) < 4 * float(est.std()) / np.sqrt(n), (float(est.mean()), h)
    grads = np.asarray(jax.vmap(jax.grad(one), in_axes=(None, 0))(theta, noise), np.float64)
    d = 1e-5
    for j in range(5):
        e = np.zeros(5)
        e[j] = d
        tp, tm = np.asarray(theta, np.float64) + e, np.asarray(theta, np.float64) - e
        fd = (exact_h(tp[:2], tp[2:4], np.exp(tp[4])) - exact_h(tm[:2], tm[2:4], np.exp(tm[4]))) / (2 * d)
        se = grads[:, j].std() / np.sqrt(len(grads))
        assert abs(grads[:, j].mean() - fd) < 4 * se + 1e-4, (j, grads[:, j].mean(), fd, se)
    np.testing.assert_allclose(grads[:, 4], 2.0, rtol=1e-5)  # d H / d log M = m, for every sample
    # the at-sample estimator moves the stored u's reconstructed direction with M: biased in log M
    clip = PolicyConfig().direction_clip
    d_old = jnp.tanh(jnp.asarray(mean, jnp.float32) + jnp.exp(jnp.asarray(log_std, jnp.float32)) * noise[:20_000])

    def at_sample(log_m):  # the stored direction re-expressed under a magnitude exp(log_m)
        return jnp.mean(
            mad_log_det_jacobian(
                d_old * m_val / jnp.exp(log_m), jnp.full((20_000,), jnp.exp(log_m)), eps=0.0, direction_clip=clip
            )
        )

    old = float(jax.grad(at_sample)(jnp.float32(np.log(m_val))))
    bias = sum(_gauss_hermite_mean(lambda y: 2 * np.sinh(y) ** 2, mean[k], np.exp(log_std[k])) for k in range(2))
    assert old > 2.0 + 0.5 * bias and bias > 2.0, (old, bias)


def test_policy_entropy_kinds(setups):
    """``evaluate_sequence(entropy_kind="action")`` is the Gaussian entropy plus the log-det term of
    the stored direction, consistent with the log-prob: log pi(u) = log N(y) - log|det|. For
    no_stability (u = y) the two kinds agree."""
    s = setups["mad_gnn"]
    r, mask = s["recs"], np.asarray(s["obs"].agent_mask)
    lp, ent_y = s["evaluate"](s["params"], s["obs"], r)
    _, ent_u = fast_jit(functools.partial(s["policy"].evaluate_sequence, entropy_kind="action"))(
        s["params"], s["obs"], r
    )
    clip = s["policy"].config.direction_clip
    log_det = mad_log_det_jacobian(r.direction, r.magnitude, direction_clip=clip)
    np.testing.assert_allclose(np.asarray(ent_u - ent_y)[mask], np.asarray(log_det)[mask], rtol=1e-4, atol=1e-4)
    y = np.arctanh(np.clip(np.asarray(r.direction, np.float64), -(1 - clip), 1 - clip))
    log_std = np.asarray(s["params"]["actor"]["direction"]["log_std"], np.float64)
    log_n = np.sum(-0.5 * ((y - np.asarray(r.mean)) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)
    np.testing.assert_allclose(np.asarray(lp)[mask], (log_n - np.asarray(log_det))[mask], rtol=1e-3, atol=1e-3)
    assert np.all(np.asarray(ent_u)[~mask] == 0)
    # the reparameterised estimate has the same value at unchanged parameters (it differs in its gradient)
    _, ent_r = fast_jit(functools.partial(s["policy"].evaluate_sequence, entropy_kind="action_reparam"))(
        s["params"], s["obs"], r
    )
    inside = mask & np.all(np.abs(np.asarray(r.direction)) < 1 - clip, -1)
    np.testing.assert_allclose(np.asarray(ent_r)[inside], np.asarray(ent_u)[inside], rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(ent_r)[~mask] == 0)
    n = setups["no_stability"]
    _, e1 = n["evaluate"](n["params"], n["obs"], n["recs"])
    _, e2 = fast_jit(functools.partial(n["policy"].evaluate_sequence, entropy_kind="action"))(
        n["params"], n["obs"], n["recs"]
    )
    np.testing.assert_array_equal(e1, e2)
    _, e3 = fast_jit(functools.partial(n["policy"].evaluate_sequence, entropy_kind="action_reparam"))(
        n["params"], n["obs"], n["recs"]
    )
    np.testing.assert_array_equal(e1, e3)
    with pytest.raises(ValueError, match="entropy kind"):
        s["policy"].entropy(None, None, mask, "bogus")


def test_stable_tanh_log_det():
    y = jnp.array([-30.0, -5.0, -0.1, 0.0, 0.3, 4.0, 40.0])
    np.testing.assert_allclose(
        log1m_tanh_sq(y)[1:-1], np.log(1 - np.tanh(np.asarray(y[1:-1], np.float64)) ** 2), rtol=1e-4
    )
    assert np.isfinite(np.asarray(log1m_tanh_sq(y))).all()


def test_saturated_direction_stays_finite():
    lp = mad_log_prob(jnp.zeros((1, 2)), jnp.zeros(2), jnp.array([[1.0, -1.0]]), jnp.array([0.5]))
    assert np.isfinite(np.asarray(lp)).all()


def test_reconstruct_direction_avoids_cancellation():
    d_old = jnp.array([[0.3, -0.99]])
    np.testing.assert_array_equal(reconstruct_direction(d_old, jnp.array([0.7]), jnp.array([0.7])), d_old)
    np.testing.assert_allclose(reconstruct_direction(d_old, jnp.array([0.7]), jnp.array([1.4])), d_old / 2)
    np.testing.assert_array_equal(reconstruct_direction(d_old, jnp.array([0.0]), jnp.array([0.0])), d_old)


def test_reevaluated_log_prob_equals_sampled_and_ratio_is_one(setups):
    for variant in ROLLOUT_VARIANTS:
        s = setups[variant]
        lp, ent = s["evaluate"](s["params"], s["obs"], s["recs"])
        np.testing.assert_allclose(lp, s["recs"].log_prob, atol=1e-5, rtol=1e-6)
        np.testing.assert_allclose(ent, s["recs"].entropy, atol=1e-6)
        # the sequence path runs the graph networks on all steps at once, so XLA may round them
        # differently from the one-step rollout: the ratio is 1 to float32 rounding. A relative
        # rounding of ~1e-7 in M moves D = (u - u_base)/M by as much, and atanh' <= 1/(2 c) = 500
        # at the direction clip c = 1e-3 amplifies it in each of the m = 2 components: below 1e-4
        # (seen: 2.4e-7 for the GNN actor, 8.1e-6 for the centralized one)
        ratio = np.asarray(jnp.exp(lp - s["recs"].log_prob))
        assert np.abs(ratio - 1).max() < 1e-4, (variant, np.abs(ratio - 1).max())


def test_ratio_under_vmap_and_grad(setups):
    """Vmapped over environments and inside value_and_grad the ratio is 1 up to float32 rounding
    (XLA may order reductions differently for other batch shapes)."""
    s = setups["mad_gnn"]
    policy, params = s["policy"], s["params"]
    keys = jax.random.split(jax.random.PRNGKey(11), N_ENVS)
    obs, recs = tree_stack([s["rollout"](params, k) for k in keys])

    def loss(p, obs, recs):
        lp, ent = jax.vmap(policy.evaluate_sequence, in_axes=(None, 0, 0))(p, obs, recs)
        ratio = jnp.exp(lp - recs.log_prob)
        return jnp.mean(ratio), ratio

    (value, ratio), g = fast_jit(jax.value_and_grad(loss, has_aux=True))(params, obs, recs)
    # ulp-level differences in M are amplified by atanh near saturated directions (|D| -> 1)
    np.testing.assert_allclose(ratio, 1.0, atol=1e-4)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(g))
    # BPTT reaches the recurrent parameters of both the magnitude (LRU) and the direction (GRU)
    lru_grad = g["actor"]["magnitude"]["ssm"]["lru"]["nu"]
    gru_grad = jax.tree_util.tree_leaves(g["actor"]["direction"]["gru"])
    assert float(jnp.abs(lru_grad).sum()) > 0 and sum(float(jnp.abs(x).sum()) for x in gru_grad) > 0


def test_reevaluation_under_new_parameters_matches_direct_formula(setups):
    """With perturbed parameters, log pi of the stored action equals the change-of-variables formula
    evaluated in float64 from u itself: D = (u - u_base) / M_new."""
    s = setups["mad_gnn"]
    policy, obs, recs = s["policy"], s["obs"], s["recs"]
    new = jax.tree_util.tree_map(lambda p: p * 1.05, s["params"])
    lp_new, _ = s["evaluate"](new, obs, recs)

    def outputs(params):
        def body(carry, inp):
            o, reset = inp
            carry = jax.tree_util.tree_map(lambda c: jnp.where(reset, 0 * c, c), carry)
            carry, out = policy.step(params, carry, o)
            return carry, out

        return jax.lax.scan(body, policy.initial_carry(), (obs, obs.t == 0))[1]

    out = fast_jit(outputs)(new)
    u = np.asarray(recs.action, np.float64)
    m_new = np.asarray(out.magnitude, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):  # padded agents have M = 0; masked out below
        d = (u - np.asarray(recs.u_base, np.float64)) / m_new[..., None]
    lim = 1 - policy.config.direction_clip  # the deployed clip, as the policy applies it
    y = np.arctanh(np.clip(d, -lim, lim))
    sd = np.exp(np.asarray(out.log_std, np.float64))[:, None, :]
    mean = np.asarray(out.mean, np.float64)
    ref = (
        np.sum(-0.5 * ((y - mean) / sd) ** 2 - np.log(sd) - 0.5 * np.log(2 * np.pi), -1)
        - 2 * np.log(m_new + 1e-6)
        - np.sum(np.log(1 - np.tanh(y) ** 2), -1)
    )
    mask = np.asarray(obs.agent_mask)
    # float32 and float64 may fall on either side of the clip right at its edge: leave those out
    sat = (np.abs(np.abs(d) - lim) < 1e-5).any(-1)
    ok = mask & ~sat
    assert ok.sum() > 20
    np.testing.assert_allclose(np.asarray(lp_new)[ok], ref[ok], rtol=1e-3, atol=1e-3)
    assert np.abs(np.asarray(lp_new) - np.asarray(recs.log_prob))[mask].max() > 1e-3  # it did change


def test_deterministic_mode_uses_the_mean(setups):
    s = setups["mad_gnn"]
    policy, params = s["policy"], s["params"]
    obs = jax.tree_util.tree_map(lambda x: x[3], s["obs"])
    carry = policy.initial_carry()
    _, r1 = s["act"](params, carry, obs, jax.random.PRNGKey(0), deterministic=True)
    _, r2 = s["act"](params, carry, obs, jax.random.PRNGKey(1), deterministic=True)
    np.testing.assert_array_equal(r1.action, r2.action)
    mask = np.asarray(obs.agent_mask)
    np.testing.assert_allclose(np.asarray(r1.direction)[mask], np.tanh(np.asarray(r1.mean))[mask], atol=1e-7)


def test_no_stability_log_prob_is_the_gaussian(setups):
    """no_stability samples an unbounded Gaussian action: its log-prob is the float64 normal
    density of the action (independent of ``gaussian_log_prob``), and the mean is the deterministic action."""
    s = setups["no_stability"]
    r = s["recs"]
    sd = np.exp(np.asarray(s["params"]["actor"]["direction"]["log_std"], np.float64))
    z = (np.asarray(r.action, np.float64) - np.asarray(r.mean, np.float64)) / sd
    want = np.sum(-0.5 * z**2 - np.log(sd) - 0.5 * np.log(2 * np.pi), -1)
    mask = np.asarray(s["obs"].agent_mask)
    np.testing.assert_allclose(np.asarray(r.log_prob)[mask], want[mask], rtol=1e-5, atol=1e-5)
    assert np.abs(np.asarray(r.action)[mask]).max() > 1.0  # unbounded: not squashed


def test_bounded_mean_keeps_the_ratio_of_saturated_actions_finite(setups):
    """The tanh-inverse trap: a re-evaluated direction is clipped at 1 - direction_clip, i.e. y <= c =
    atanh(1 - clip). With an unbounded mean far beyond c, a saturated sample's log-prob is the far
    tail of the Gaussian at c, and a 1% change of the mean head moves it by nats (one training seed
    diverged this way). ``bound_mean`` caps the mean at c: the same change then moves log pi by
    less than PPO's clip range, and near zero the bounded mean is the raw one."""
    c = np.arctanh(1 - PolicyConfig().direction_clip)
    obs = reset(jax.random.PRNGKey(0), ENV, ENV.max_agents)[0]
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    moved = {}
    assert setups["mad_gnn"]["policy"].config == PolicyConfig(bound_mean=True)
    for bound in (True, False):
        policy = make_policy(PolicyConfig(bound_mean=bound), nav.spec(ENV))
        params = jax.tree.map(lambda x: x, setups["mad_gnn"]["params"])  # the bound adds no parameter
        head = params["actor"]["direction"]["mean"]
        params["actor"]["direction"]["mean"] = {**head, "kernel": head["kernel"] * 3000.0}  # raw means ~ 10
        params["actor"]["direction"]["log_std"] = jnp.log(jnp.array([0.38, 0.38]))
        nudged = jax.tree.map(lambda x: x, params)
        nudged["actor"]["direction"]["mean"] = {**head, "kernel": head["kernel"] * 3000.0 * 1.01}
        carry = policy.initial_carry()

        @fast_jit
        def log_ratio(params, nudged):
            _, rec = jax.vmap(lambda k: policy.act(params, carry, obs, k))(keys)
            out = policy.step(nudged, carry, obs)[1]
            return rec, jax.vmap(lambda r: policy.log_prob(out, r, obs.agent_mask))(rec) - rec.log_prob

        rec, lr = log_ratio(params, nudged)
        saturated = np.asarray(jnp.any(jnp.abs(rec.direction) > 1 - PolicyConfig().direction_clip, -1))
        assert saturated.sum() > 20
        moved[bound] = float(jnp.abs(lr)[saturated].max())
        if bound:
            assert float(jnp.abs(rec.mean).max()) <= c + 1e-5
        else:
            assert float(jnp.abs(rec.mean).max()) > 2 * c
    # bounded, a 1% change of the head moves no ratio out of PPO's clip range (log 1.2); unbounded by e^10
    assert moved[True] < np.log(1.2) and moved[False] > 1.0, moved
    raw = jnp.linspace(-0.1, 0.1, 11)

    def bounded_mean(raw, cfg):  # the mean the variant's action distribution gives the head's raw output
        return policy_parts(cfg, nav.spec(ENV)).distribution.bound_mean(raw)

    np.testing.assert_allclose(bounded_mean(raw, PolicyConfig()), raw, rtol=1e-3, atol=1e-7)
    np.testing.assert_array_equal(bounded_mean(raw * 100, PolicyConfig(variant="no_stability")), raw * 100)
    tanh_cfg = PolicyConfig(variant="no_stability", no_stability_action="tanh")  # squashed too: bounded
    assert float(jnp.abs(bounded_mean(raw * 1000, tanh_cfg)).max()) <= c + 1e-5


def test_no_stability_tanh_action_is_the_papers_m_equals_one():
    """``no_stability_action "tanh"``: u = tanh(y) with no base controller (the paper's M_t = 1).
    Its sampled log-prob is distrax's change of variables through Tanh evaluated at u (float64
    Gaussian, independent of our formula), its re-evaluation gives a ratio of 1, and its "action"
    entropy adds exactly the tanh's log-det-Jacobian, log pi(u) = log N(y) - log|det|."""
    cfg = PolicyConfig(variant="no_stability", no_stability_action="tanh")
    policy = make_policy(cfg, nav.spec(ENV))
    # the squashing adds no parameter: the gaussian no_stability policy's initialisation is this one's
    params = fresh_params(PolicyConfig(variant="no_stability"), 0)
    assert jax.tree.structure(params) == jax.tree.structure(jax.eval_shape(policy.init, jax.random.PRNGKey(0)))
    # a wide Gaussian, so that some directions saturate
    params["actor"]["direction"]["log_std"] = jnp.array([0.7, 0.4])
    obs_seq, r = make_rollout(policy, ENV, ENV.max_agents - 1, horizon=12)(params, jax.random.PRNGKey(3))
    mask = np.asarray(obs_seq.agent_mask)
    u = np.asarray(r.action, np.float64)
    assert np.all(np.abs(u) < 1) and np.abs(u[mask]).max() > 0.9
    np.testing.assert_array_equal(r.action, r.direction)
    np.testing.assert_array_equal(np.asarray(r.u_base), 0.0)
    sd = np.exp(np.asarray(params["actor"]["direction"]["log_std"], np.float64))
    with jax.enable_x64(True):
        dist = distrax.Transformed(
            distrax.MultivariateNormalDiag(jnp.asarray(r.mean, jnp.float64), jnp.asarray(sd)),
            distrax.Block(distrax.Tanh(), 1),
        )
        want = np.asarray(dist.log_prob(jnp.asarray(u)))
    clip = cfg.direction_clip
    inside = mask & np.all(np.abs(u) < 1 - clip, -1)  # the clip moves saturated samples, by design
    np.testing.assert_allclose(np.asarray(r.log_prob)[inside], want[inside], rtol=1e-4, atol=1e-3)
    lp, ent_y = fast_jit(policy.evaluate_sequence)(params, obs_seq, r)
    np.testing.assert_allclose(np.asarray(lp)[mask], np.asarray(r.log_prob)[mask], atol=1e-4)
    _, ent_u = fast_jit(functools.partial(policy.evaluate_sequence, entropy_kind="action"))(params, obs_seq, r)
    log_det = mad_log_det_jacobian(r.direction, jnp.ones(mask.shape), eps=0.0, direction_clip=clip)
    np.testing.assert_allclose(np.asarray(ent_u - ent_y)[mask], np.asarray(log_det)[mask], rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(ent_u - ent_y)[mask] < 0)  # squashing can only lower the entropy
    with pytest.raises(ValueError, match="no_stability_action"):
        PolicyConfig(no_stability_action="tanh")  # a MAD variant squashes by construction
    with pytest.raises(ValueError, match="no_stability_action"):
        PolicyConfig(variant="no_stability", no_stability_action="clip")


# --------------------------------------------------------------------------------------------
# recurrence


def test_sequence_equals_stepwise_with_resets(setups):
    """evaluate_sequence (one scan) resets where obs.t == 0 exactly like act does."""
    s = setups["mad_gnn"]
    obs = s["obs"]
    assert int((np.asarray(obs.t) == 0).sum()) >= 3  # the rollout crosses episode boundaries
    explicit, _ = s["evaluate"](s["params"], obs, s["recs"], obs.t == 0)
    # equal up to float32 rounding of the time-batched graph networks: a relative ~1e-6 in M moves
    # the re-evaluated y = atanh(D M_old / M) by up to 1e-6 / (1 - D^2) (test_ppo's RATIO_ROUNDING)
    d = np.asarray(s["recs"].direction, np.float64)
    slope = np.max(1.0 / (1.0 - np.minimum(d**2, 1 - 1e-3)), axis=-1)
    lp = np.asarray(s["recs"].log_prob, np.float64)
    np.testing.assert_array_less(np.abs(np.asarray(explicit) - lp), 1e-6 * (1 + np.abs(lp)) * slope)
    # without the mid-sequence resets the result differs (the carry matters)
    no_reset = jnp.zeros(T, bool).at[0].set(True)
    other, _ = s["evaluate"](s["params"], obs, s["recs"], no_reset)
    assert np.abs(np.asarray(other - explicit)[11:]).max() > 1e-4


def test_bptt_gradient_equals_unrolled_loop(setups):
    """The scan in evaluate_sequence differentiates exactly like a Python-unrolled recurrence
    (across an episode reset at t = 10)."""
    s = setups["mad_gnn"]
    policy, params = s["policy"], s["params"]
    steps = 2
    obs, recs = jax.tree_util.tree_map(lambda x: x[9 : 9 + steps], (s["obs"], s["recs"]))
    assert int(obs.t[1]) == 0  # a reset inside the window
    first = jnp.zeros(steps, bool).at[0].set(True) | (obs.t == 0)
    reset_at = np.asarray(obs.t) == 0

    def scanned(p):
        return jnp.sum(policy.evaluate_sequence(p, obs, recs, first)[0])

    def unrolled(p):
        carry, total = policy.initial_carry(), 0.0
        for t in range(steps):
            o = jax.tree_util.tree_map(lambda x: x[t], obs)
            r = jax.tree_util.tree_map(lambda x: x[t], recs)
            if t > 0 and reset_at[t]:
                carry = policy.initial_carry()
            carry, out = policy.step(p, carry, o)
            total = total + jnp.sum(policy.log_prob(out, r, o.agent_mask))
        return total

    g1 = fast_jit(jax.grad(scanned))(params)
    g2 = fast_jit(jax.grad(unrolled))(params)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g2)):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4)


# --------------------------------------------------------------------------------------------
# stability-relevant exactness


def test_zero_disturbance_gives_exactly_the_base_controller(setups):
    for variant in ("mad_gnn", "centralized_actor"):
        s = setups[variant]
        obs = s["obs"].replace(disturbance=jnp.zeros_like(s["obs"].disturbance))
        policy, params = s["policy"], s["params"]

        def run(obs):
            def body(carry, o):
                carry, rec = policy.act(params, carry, o, jax.random.PRNGKey(0))
                return carry, rec

            return jax.lax.scan(body, policy.initial_carry(), obs)[1]

        r = fast_jit(run)(obs)
        assert (np.asarray(r.magnitude) == 0).all()
        np.testing.assert_array_equal(r.action, r.u_base)


# --------------------------------------------------------------------------------------------
# padding, N-transfer, ablation constraints


def _positions(n, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.9, 0.9, (n, 2)), rng.uniform(-0.7, 0.7, (n, 2)), rng.uniform(-0.7, 0.7, (2, 2))


def test_padded_env_equals_unpadded_env(setups):
    s = setups["mad_gnn"]
    policy, params, act, value = s["policy"], s["params"], s["act"], s["value"]
    agents, goals, obstacles = _positions(3, 0)
    small_env = dataclasses.replace(ENV, max_agents=3)
    obs_big, _ = reset_to(ENV, agents, goals, obstacles)
    obs_small, _ = reset_to(small_env, agents, goals, obstacles)
    w = jax.random.normal(jax.random.PRNGKey(0), (3, 4)) * 0.1
    obs_big = obs_big.replace(disturbance=obs_big.disturbance.at[:3].set(w))
    obs_small = obs_small.replace(disturbance=w)
    _, r_big = act(params, policy.initial_carry(), obs_big, jax.random.PRNGKey(0), deterministic=True)
    _, r_small = act(params, policy.initial_carry(num_agents=3), obs_small, jax.random.PRNGKey(0), deterministic=True)
    np.testing.assert_allclose(r_big.action[:3], r_small.action, atol=1e-5)
    np.testing.assert_allclose(r_big.magnitude[:3], r_small.magnitude, atol=1e-6)
    np.testing.assert_allclose(r_big.log_prob[:3], r_small.log_prob, atol=1e-4)
    np.testing.assert_allclose(value(params, obs_big)[:3], value(params, obs_small), atol=1e-5)


def test_params_from_n5_run_at_n50():
    env5, env50 = EnvParams(max_agents=5, num_obstacles=3), EnvParams(max_agents=50, num_obstacles=3)
    pol5 = make_policy(PolicyConfig(), nav.spec(env5))
    params = fresh_params(pol5.config, 0)
    pol50 = make_policy(PolicyConfig(), nav.spec(env50))
    shapes50 = jax.eval_shape(pol50.init, jax.random.PRNGKey(0))
    assert jax.tree_util.tree_map(jnp.shape, params) == jax.tree_util.tree_map(lambda x: x.shape, shapes50)
    obs, _ = fast_jit(reset, static_argnums=(1, 2))(jax.random.PRNGKey(1), env50, 50)
    carry, rec = fast_jit(pol5.act)(params, pol50.initial_carry(), obs, jax.random.PRNGKey(2))
    assert rec.action.shape == (50, 2) and np.isfinite(np.asarray(rec.action)).all()
    assert fast_jit(pol5.value)(params, obs).shape == (50,)


def test_centralized_parts_reject_other_n(setups):
    s = setups["centralized_actor"]
    other = dataclasses.replace(ENV, max_agents=ENV.max_agents + 1)
    obs, _ = reset(jax.random.PRNGKey(0), other, 3)
    with pytest.raises(ValueError, match="centralized actor was built for N=4 agents"):
        s["policy"].act(s["params"], s["policy"].initial_carry(num_agents=5), obs, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="num_agents"):
        make_policy(PolicyConfig(variant="centralized_actor", num_agents=3), nav.spec(ENV))
    m = setups["mlp_critic"]
    with pytest.raises(ValueError, match="mlp_critic"):
        m["policy"].value(m["params"], obs)
    # its actor is the MAD-GNN actor (same parameter tree), which runs at any N (test_params_from_n5_run_at_n50)
    assert jax.tree_util.tree_structure(m["params"]["actor"]) == jax.tree_util.tree_structure(
        setups["mad_gnn"]["params"]["actor"]
    )


def test_values_per_agent_and_vmap(setups):
    for variant in ("mad_gnn", "mlp_critic"):  # the GNN critic is the same module in the other variants
        s = setups[variant]
        v = fast_jit(jax.vmap(s["policy"].value, in_axes=(None, 0)))(s["params"], s["obs"])
        assert v.shape == (T, ENV.max_agents)
        mask = np.asarray(s["obs"].agent_mask)
        assert (np.asarray(v)[~mask] == 0).all() and np.isfinite(np.asarray(v)).all()


def test_reconstruction_with_a_changed_base_controller():
    d_old, m_old, m_new = jnp.array([[0.3, -0.9]]), jnp.array([0.7]), jnp.array([1.1])
    ub_old, ub_new = jnp.array([[0.2, 0.1]]), jnp.array([[0.25, -0.3]])
    u = ub_old + m_old[:, None] * d_old
    d_new = reconstruct_direction(d_old, m_old, m_new, ub_old, ub_new)
    np.testing.assert_allclose(ub_new + m_new[:, None] * d_new, u, atol=1e-6)


def test_learnable_kp_is_positive_and_reevaluates(setups):
    policy = make_policy(PolicyConfig(learn_kp=True, kp=0.8), nav.spec(ENV))
    shapes = jax.eval_shape(policy.init, jax.random.PRNGKey(0))
    assert shapes["actor"]["log_kp"].shape == ()
    # the mad_gnn parameters plus the learnable gain (initialised at log(kp))
    base = setups["mad_gnn"]["params"]
    params = {"actor": dict(base["actor"], log_kp=jnp.log(jnp.float32(0.8))), "critic": base["critic"]}
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(shapes)
    obs_seq = jax.tree_util.tree_map(lambda x: x[:4], setups["mad_gnn"]["obs"])
    params2 = jax.tree_util.tree_map(lambda x: x, params)
    params2["actor"]["log_kp"] = params["actor"]["log_kp"] - 5.0  # exp(.) stays positive

    @fast_jit
    def run(params, params2):
        def body(carry, inp):
            o, k = inp
            return policy.act(params, carry, o, k)

        _, recs = jax.lax.scan(body, policy.initial_carry(), (obs_seq, jax.random.split(jax.random.PRNGKey(1), 4)))
        lp, _ = policy.evaluate_sequence(params, obs_seq, recs)
        lp2, _ = policy.evaluate_sequence(params2, obs_seq, recs)
        _, out2 = policy.step(params2, policy.initial_carry(), jax.tree_util.tree_map(lambda x: x[0], obs_seq))
        return recs, lp, lp2, out2

    recs, lp, lp2, out2 = run(params, params2)
    np.testing.assert_allclose(lp, recs.log_prob, atol=1e-5)
    assert np.isfinite(np.asarray(lp2)).all() and np.abs(np.asarray(lp2 - lp)).max() > 1e-3
    np.testing.assert_allclose(out2.u_base, 0.8 * np.exp(-5.0) * obs_seq.agent_obs[0, :, 4:6], rtol=1e-5, atol=1e-8)


def test_magnitude_gain_bound_is_finite(setups):
    for variant in ("mad_gnn", "centralized_actor"):
        s = setups[variant]
        b = float(s["policy"].magnitude_gain_bound(s["params"]))
        assert np.isfinite(b) and b > 0
    with pytest.raises(ValueError):
        setups["no_stability"]["policy"].magnitude_gain_bound(setups["no_stability"]["params"])


def test_safe_norm_is_abs_for_one_output_and_has_a_zero_gradient_at_zero():
    from mad_gnn.networks import safe_norm

    s = jnp.array([[-0.3], [0.0], [2.0]])
    np.testing.assert_array_equal(safe_norm(s), jnp.abs(s[:, 0]))
    v = jnp.zeros((3, 16)).at[0, 3].set(-0.5)
    np.testing.assert_allclose(safe_norm(v), [0.5, 0.0, 0.0])
    g = jax.grad(lambda x: safe_norm(x).sum())(v)
    assert np.isfinite(np.asarray(g)).all() and float(jnp.abs(g[1:]).max()) == 0.0


@pytest.mark.parametrize("k", [1, 4])
def test_magnitude_is_the_saturated_norm_of_the_ssm_output(k):
    env = EnvParams(max_agents=3, num_obstacles=1)
    policy = make_policy(PolicyConfig(mag_out_dim=k), nav.spec(env))
    # the first k of the default policy's 16 SSM outputs: its parameters, the output layers cut to k
    params = cut_to(fresh_params(PolicyConfig(), 0), jax.eval_shape(policy.init, jax.random.PRNGKey(0)))
    obs, _ = reset(jax.random.PRNGKey(1), env, 3)
    carry = policy.initial_carry()
    _, s = fast_jit(policy.magnitude_unsaturated)(params, carry.lru, obs)  # jitted: op by op is slower
    _, out = fast_jit(policy.step)(params, carry, obs)
    assert s.shape == (3, k)
    want = np.minimum(np.linalg.norm(np.asarray(s, np.float64), axis=-1), 2.0)
    np.testing.assert_allclose(out.magnitude, want, rtol=1e-5)


def test_probe_magnitude_scale_multiplies_the_ssm_output_and_keeps_the_rest():
    """``probe_magnitude --magnitude-scale c``: the SSM's output is exactly c times the trained
    one (so M = min(c ||SSM||, m_max)), and no other parameter moves."""
    from experiments.research.magnitude import scale_magnitude

    env = EnvParams(max_agents=3, num_obstacles=1)
    policy = make_policy(PolicyConfig(), nav.spec(env))
    params = fresh_params(policy.config, 0)
    obs, _ = reset(jax.random.PRNGKey(1), env, 3)
    xi = policy.initial_carry().lru
    scaled = scale_magnitude(params, 1.7)
    _, s = fast_jit(policy.magnitude_unsaturated)(params, xi, obs)
    _, s2 = fast_jit(policy.magnitude_unsaturated)(scaled, xi, obs)
    np.testing.assert_allclose(s2, 1.7 * s, rtol=1e-5, atol=1e-7)
    moved = [
        jax.tree_util.keystr(path)
        for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(params)[0], jax.tree.leaves(scaled))
        if not np.array_equal(a, b)
    ]
    assert moved == [
        "['actor']['magnitude']['ssm']['nn3']['kernel']",
        "['actor']['magnitude']['ssm']['skip']['kernel']",
    ]
