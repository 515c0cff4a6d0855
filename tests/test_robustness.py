"""Communication faults as scenario options, the pieces of Theorem 2's bound, and a small version of
every robustness experiment (``experiments/paper/robustness.py``, navigation and the power grid)
asserting its properties."""

import dataclasses
import functools
import json
import math
import pathlib
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import navigation as nav
from envs import power_grid as pg
from envs.navigation import EnvParams
from experiments.paper import robustness as rb
from mad_gnn import checkpoint as ckpt
from mad_gnn.config import TrainConfig
from mad_gnn.gnn import MagnitudeGNN, magnitude_gnn_gain_bound, magnitude_gnn_perturbation_terms
from mad_gnn.lru import StableSSM, ssm_lipschitz_bound
from mad_gnn.policy import PolicyConfig, make_policy
from mad_gnn.rollout import rollout
from tests import helpers_reference as ref

# Tests run small programs: XLA's backend optimisation level 0 halves compile time.
fast_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})
ENV = EnvParams(max_agents=6, num_obstacles=2)


def radius_graph(state, params):
    """The radius rule, in numpy: active entities closer than the radius (and apart)."""
    pos = np.concatenate([np.asarray(state.agent_pos), np.asarray(state.goal_pos), np.asarray(state.obstacle_pos)])
    n, A = int(state.num_agents), params.max_agents
    mask = np.r_[np.arange(A) < n, np.arange(A) < n, np.ones(params.num_obstacles, bool)]
    d = np.sqrt(((pos[:, None] - pos[None]) ** 2).sum(-1))
    adj = (d > 0) & (d < params.comm_radius) & mask[:, None] & mask[None, :]
    return adj, d


@functools.lru_cache(maxsize=None)
def episode_fn(params, steps):
    """One compiled program per scenario: a start of 4 agents in random places (``reset_to``: no
    placement search to compile) and ``steps`` random-action steps."""

    def run(key):
        k0, key = jax.random.split(key)
        pos = jax.random.uniform(k0, (2 * 4 + params.num_obstacles, 2), minval=-0.9, maxval=0.9)
        first = nav.reset_to(params, pos[:4], pos[4:8], pos[8:], key=k0)[::-1]  # (state, obs)

        def body(c, k):
            k_a, k_s = jax.random.split(k)
            a = jax.random.uniform(k_a, (params.max_agents, 2), minval=-1, maxval=1)
            obs, state, *_ = nav.step(k_s, c[0], a, params)
            return (state, obs), (state, obs)

        return first, jax.lax.scan(body, first, jax.random.split(key, steps))[1]

    return fast_jit(run)


def some_steps(params, seed=0, steps=3):
    """``[(state, obs)]`` after reset and a few random steps; the keys depend only on ``seed``."""
    first, traj = jax.device_get(episode_fn(params, steps)(jax.random.PRNGKey(seed)))
    return [first] + [jax.tree.map(lambda x: x[t], traj) for t in range(steps)]


# --------------------------------------------------------------------------------------------
# the scenario options


def test_zero_drop_is_todays_radius_graph_bit_for_bit():
    faultless = some_steps(ENV)
    zero = some_steps(dataclasses.replace(ENV, link_drop_prob=0.0, link_drop_symmetric=False))
    for (s, o), (s0, o0) in zip(faultless, zero):
        adj, d = radius_graph(s, ENV)
        np.testing.assert_array_equal(np.asarray(o.adj), adj)
        np.testing.assert_allclose(np.asarray(o.edges[..., 0]), np.where(adj, d, 0.0), atol=1e-6)
        jax.tree.map(np.testing.assert_array_equal, (s, o), (s0, o0))  # every output, bit for bit


@pytest.mark.parametrize("radius", [0.25, 2.0])
def test_radius_sets_the_graph(radius):
    params = dataclasses.replace(ENV, comm_radius=radius)
    for s, _ in some_steps(ENV):
        np.testing.assert_array_equal(nav.observe(s, params).adj, radius_graph(s, params)[0])


def test_drop_one_means_no_agent_hears_another():
    params = dataclasses.replace(ENV, link_drop_prob=1.0)
    for t, (s, o) in enumerate(some_steps(ENV)):
        assert np.asarray(o.adj).any()  # there are links to drop
        o = nav.observe(s, params, jax.random.PRNGKey(t))
        assert not np.asarray(o.adj).any() and not np.asarray(o.edges[..., 0]).any()


def test_faults_change_the_graph_and_nothing_else():
    """Same state, action and key: the physics, disturbance, rewards and features are those of the
    fault-free scenario; the graph is a subgraph of the radius graph, and changes from step to step."""
    params = dataclasses.replace(ENV, link_drop_prob=0.5)
    faulty, clean = some_steps(params), some_steps(ENV)
    kept = []
    for (s, o), (s0, o0) in zip(faulty, clean):
        jax.tree.map(np.testing.assert_array_equal, s, s0)
        np.testing.assert_array_equal(o.nodes, o0.nodes)
        np.testing.assert_array_equal(o.disturbance, o0.disturbance)
        adj, adj0 = np.asarray(o.adj), np.asarray(o0.adj)
        assert not (adj & ~adj0).any()
        np.testing.assert_array_equal(adj, adj.T)  # symmetric by default
        np.testing.assert_array_equal(np.asarray(o.edges[..., 0]), np.where(adj, np.asarray(o0.edges[..., 0]), 0.0))
        kept.append(adj[adj0])
    assert 0 < np.concatenate(kept).mean() < 1
    assert len({a.tobytes() for a in kept}) > 1  # a fresh draw at every step


def test_dropped_links_statistics():
    """Independent per link at rate p; symmetric pairs share a draw; nested in p for one key."""
    E, keys = 60, jax.random.split(jax.random.PRNGKey(0), 20)
    off = ~np.eye(E, dtype=bool)
    draw = jax.jit(jax.vmap(nav.dropped_links, (0, None, None, None)), static_argnums=1)
    sym, asym = np.asarray(draw(keys, E, 0.3, True)), np.asarray(draw(keys, E, 0.3, False))
    for d in (sym, asym):
        assert abs(d[:, off].mean() - 0.3) < 0.01
    assert (sym == sym.transpose(0, 2, 1)).all()
    both = (asym & asym.transpose(0, 2, 1))[:, off].mean()
    assert abs(both - 0.09) < 0.01  # the two directions are independent: p^2
    low = np.asarray(draw(keys, E, 0.1, True))
    assert not (low & ~sym).any()
    assert not np.asarray(draw(keys, E, 0.0, False)).any() and np.asarray(draw(keys, E, 1.0, False)).all()


@pytest.mark.parametrize(
    "bad, field",
    [
        (dict(link_drop_prob=-0.1), "link_drop_prob"),
        (dict(link_drop_prob=1.5), "link_drop_prob"),
        (dict(link_drop_prob=float("nan")), "link_drop_prob"),
        (dict(link_drop_prob=True), "link_drop_prob"),
        (dict(link_drop_prob="0.5"), "link_drop_prob"),
        (dict(link_drop_symmetric=1), "link_drop_symmetric"),
        (dict(comm_radius=0.0), "comm_radius"),
        (dict(comm_radius=-1.0), "comm_radius"),
        (dict(comm_radius=float("inf")), "comm_radius"),
    ],
)
def test_bad_fault_options_name_the_field(bad, field):
    with pytest.raises(ValueError, match=f"EnvParams.{field}"):
        EnvParams(**bad)


def test_dropping_links_needs_a_key():
    params = dataclasses.replace(ENV, link_drop_prob=0.5)
    state, _ = some_steps(ENV)[0]
    with pytest.raises(ValueError, match="key"):
        nav.observe(state, params)
    pos = np.zeros((3, 2)) + np.arange(3)[:, None] * 0.3
    with pytest.raises(ValueError, match="key"):
        nav.reset_to(params, pos, -pos, np.ones((2, 2)))
    nav.reset_to(params, pos, -pos, np.ones((2, 2)), key=jax.random.PRNGKey(1))


def test_runs_saved_with_edge_radius_read_as_comm_radius(tmp_path):
    saved = TrainConfig().to_dict()
    saved["env"]["edge_radius"] = saved["env"].pop("comm_radius") * 0.7
    for name in ("link_drop_prob", "link_drop_symmetric"):
        del saved["env"][name]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    old = ckpt.read_config(tmp_path)
    assert old.env.comm_radius == pytest.approx(0.7) and old.env.link_drop_prob == 0.0
    saved["env"]["comm_radius"] = 1.0
    (tmp_path / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ckpt.CheckpointError, match="edge_radius"):
        ckpt.read_config(tmp_path)


def test_a_run_trained_with_faults_is_refused_not_measured_against_another_baseline(tmp_path, capsys):
    """The experiment's nominal loop has no link drops and the exact model; a run trained with link
    drops is refused with its field named, and nothing is written."""
    import shutil

    shipped = pathlib.Path(__file__).parents[1] / "experiments" / "checkpoints" / "mad_gnn_n5"
    run = tmp_path / "run"
    shutil.copytree(shipped, run)
    saved = json.loads((run / "config.json").read_text())
    saved["env"]["link_drop_prob"] = 0.1
    (run / "config.json").write_text(json.dumps(saved))
    assert rb.main(["--run", str(run), "--out", str(tmp_path / "out"), "--ns", "5", "--episodes", "1"]) == 2
    assert "link_drop_prob" in capsys.readouterr().err
    assert not any((tmp_path / "out").glob("*.json"))


# --------------------------------------------------------------------------------------------
# the pieces of Theorem 2's bound


def _perturbed(params, eps, key):
    def leaf(path, x):
        names = [getattr(k, "key", None) for k in path]
        if names[-2] in ("value", "root"):
            leaf_key = jax.random.fold_in(key, zlib.crc32(jax.tree_util.keystr(path).encode()))  # one per leaf
            return x + eps * jnp.linalg.norm(x, 2) * jax.random.normal(leaf_key, x.shape)
        return x

    return jax.tree_util.tree_map_with_path(leaf, params)


def test_lemma1_bound_holds_when_weights_and_graph_both_change():
    """Lemma 1: ``||Phi(X; G) - Phi_hat(X; G_hat)||_F <= lemma ||X||_F`` for graphs of the given maximum
    degrees, whatever the attention does; ``prod zeta`` is ``gamma(Phi_hat)``; the bound grows with
    the perturbation. Two heads and three layers: the general case of the formula."""
    E, rng, heads = 14, np.random.default_rng(0), 2
    gnn = MagnitudeGNN((8, 8, 4), heads=heads)
    params = fast_jit(lambda k: gnn.init(k, jnp.zeros((E, 4)), jnp.ones((E, E), bool), jnp.ones(E, bool)))(
        jax.random.PRNGKey(0)
    )["params"]
    params = jax.tree.map(lambda x: 3.0 * x, params)  # large weights: large attention changes
    apply = fast_jit(lambda p, x, a: gnn.apply({"params": p}, x, a, jnp.ones(E, bool)))
    terms_of = fast_jit(functools.partial(magnitude_gnn_perturbation_terms, heads=heads))
    gain_of = fast_jit(functools.partial(magnitude_gnn_gain_bound, heads=heads))
    ratios, lemmas = [], []
    for trial, eps in enumerate([1e-3, 1.0, 1.0]):
        hat = _perturbed(params, eps, jax.random.PRNGKey(trial))
        adj, adj_hat = (np.triu(rng.random((E, E)) < q, 1) for q in (0.3, 0.6))
        adj, adj_hat = adj | adj.T, adj_hat | adj_hat.T
        if trial == 2:
            adj_hat = adj  # the same graph: only the weights changed
        deg, deg_hat = adj.sum(1).max(), adj_hat.sum(1).max()
        terms = terms_of(params, hat, int(deg), int(deg_hat))
        lemmas.append(float(terms_of(params, hat, 5, 5)["lemma"]))
        np.testing.assert_allclose(terms["gain_hat"], gain_of(hat, int(deg_hat)), rtol=1e-5)
        x = jnp.asarray(rng.normal(size=(8, E, 4)), jnp.float32)
        out, out_hat = apply(params, x, jnp.asarray(adj)), apply(hat, x, jnp.asarray(adj_hat))
        diff = np.linalg.norm(np.asarray(out - out_hat).reshape(8, -1), axis=-1)
        ratios += list(diff / (float(terms["lemma"]) * np.linalg.norm(np.asarray(x).reshape(8, -1), axis=-1)))
    print(f"measured / Lemma 1 bound: max {max(ratios):.3g}")
    assert 0 < max(ratios) <= 1.0
    zero = float(terms_of(params, params, 5, 5)["lemma"])  # the support may still change: not 0
    assert zero < lemmas[0] < lemmas[1]


def test_lemma1_terms_are_the_papers_formula():
    """``magnitude_gnn_perturbation_terms`` against Lemma 1 written out again in float64 numpy from the
    paper: rho_j = ||S|| ||W^j|| + ||B^j||, zeta_v = ||S^|| ||W^^v|| + ||B^^v||, Delta_i = ||dS|| ||dW^i||
    + ||dS|| ||W^i|| + ||dB^i|| + ||S|| ||dW^i||, bound = sum_i Delta_i prod_{j>i} rho_j prod_{v<i} zeta_v,
    with ||S|| <= sqrt(degree + 1) (self loops), ||dS|| <= ||S|| + ||S^||, and every ||W|| the mean over
    heads. The bound-holds test above cannot see a swapped or dropped term (the bound is loose); this can."""
    E, heads, (deg, deg_hat) = 9, 2, (3, 6)
    gnn = MagnitudeGNN((8, 6, 4), heads=heads)
    params = fast_jit(lambda k: gnn.init(k, jnp.zeros((E, 5)), jnp.ones((E, E), bool), jnp.ones(E, bool)))(
        jax.random.PRNGKey(4)
    )["params"]
    hat = jax.tree.map(
        lambda x, y: x + 0.3 * y,
        params,
        fast_jit(lambda k: gnn.init(k, jnp.zeros((E, 5)), jnp.ones((E, E), bool), jnp.ones(E, bool)))(
            jax.random.PRNGKey(5)
        )["params"],
    )  # every value, root (and attention) kernel moves
    got = magnitude_gnn_perturbation_terms(params, hat, deg, deg_hat, heads=heads)

    def norms(layer):
        v = np.asarray(layer["value"]["kernel"], np.float64)
        w = np.mean([np.linalg.norm(v.reshape(v.shape[0], heads, -1)[:, h, :], 2) for h in range(heads)])
        return w, np.linalg.norm(np.asarray(layer["root"]["kernel"], np.float64), 2)

    s, s_hat = np.sqrt(deg + 1.0), np.sqrt(deg_hat + 1.0)
    d_s = s + s_hat
    rho, zeta, delta = [], [], []
    for i in range(3):
        layer, layer_hat = params[f"layers_{i}"], hat[f"layers_{i}"]
        (w, b), (w_hat, b_hat) = norms(layer), norms(layer_hat)
        v, v_hat = (np.asarray(p["value"]["kernel"], np.float64) for p in (layer, layer_hat))
        dv = (v_hat - v).reshape(v.shape[0], heads, -1)
        d_w_heads = [np.linalg.norm(dv[:, h, :], 2) for h in range(heads)]
        w_heads = [np.linalg.norm(v.reshape(v.shape[0], heads, -1)[:, h, :], 2) for h in range(heads)]
        d_b = np.linalg.norm(
            np.asarray(layer_hat["root"]["kernel"], np.float64) - np.asarray(layer["root"]["kernel"]), 2
        )
        rho.append(s * w + b)
        zeta.append(s_hat * w_hat + b_hat)
        delta.append(np.mean([d_s * dw + d_s * wh + s * dw for dw, wh in zip(d_w_heads, w_heads)]) + d_b)
    lemma = sum(delta[i] * np.prod(rho[i + 1 :]) * np.prod(zeta[:i]) for i in range(3))
    np.testing.assert_allclose(got["rho"], rho, rtol=1e-5)
    np.testing.assert_allclose(got["zeta"], zeta, rtol=1e-5)
    np.testing.assert_allclose(got["delta"], delta, rtol=1e-5)
    np.testing.assert_allclose(float(got["lemma"]), lemma, rtol=1e-5)
    np.testing.assert_allclose(float(got["gain_hat"]), np.prod(zeta), rtol=1e-5)
    assert not np.allclose(rho, zeta, rtol=1e-2)  # the two GNNs differ, so a swap of rho and zeta would show


def test_ssm_incremental_gain_bound_holds():
    ssm = StableSSM(state_dim=16, lru_out=16, hidden=16, out_dim=3, r_min=0.9, r_max=0.99)
    params = fast_jit(lambda k: ref.init(ssm, k, jnp.zeros((10, 4, 6))))(jax.random.PRNGKey(0))["params"]
    bound = float(fast_jit(ssm_lipschitz_bound)(params))
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    z = 3.0 * jax.random.normal(k1, (6, 20, 4, 6))
    dz = jnp.asarray([1.0, 0.1, 0.01] * 2)[:, None, None, None] * jax.random.normal(k2, z.shape)
    run = fast_jit(jax.vmap(lambda z: ref.sequence(ssm, {"params": params}, z)[1]))
    ratio = jnp.linalg.norm((run(z + dz) - run(z)).reshape(6, -1), axis=-1) / jnp.linalg.norm(
        dz.reshape(6, -1), axis=-1
    )
    assert 0 < float(ratio.max()) <= bound


def test_plant_gain_is_the_linear_plants_l2_gain():
    """``plant_gain`` is the H-infinity norm of the contact-free plant under ``u_base``: nav.physics
    is that linear map away from contacts, random inputs stay below the gain, a sinusoid at the
    peak reaches it."""
    params, kp = EnvParams(max_agents=1, num_obstacles=0), 1.0
    gamma = rb.plant_gain(params, kp)
    k = params.sensitivity * params.dt / params.mass
    a = np.array([[1 - k * kp * params.dt, (1 - params.damping) * params.dt], [-k * kp, 1 - params.damping]])
    b = np.array([k * params.dt, k])
    c = np.array([0.4, -0.3])

    @fast_jit
    def one_step():
        _, state = nav.reset_to(params, jnp.array([[0.3, -0.2]]), jnp.array([[0.1, 0.1]]), jnp.zeros((0, 2)))
        state = state.replace(agent_vel=jnp.array([[0.2, -0.1]]))
        return state, nav.physics(params, state, kp * (state.goal_pos - state.agent_pos) + c)

    state, (pos, vel) = one_step()
    for axis in range(2):
        e = np.array([state.agent_pos[0, axis] - state.goal_pos[0, axis], state.agent_vel[0, axis]])
        np.testing.assert_allclose(
            [pos[0, axis] - state.goal_pos[0, axis], vel[0, axis]], a @ e + b * c[axis], rtol=1e-5, atol=1e-6
        )

    def response(inputs):  # ||e||_2 / ||c||_2 of every row of inputs (K, T), from e = 0
        x, energy = np.zeros((inputs.shape[0], 2)), 0.0
        for t in range(inputs.shape[1]):
            x = x @ a.T + inputs[:, t : t + 1] * b
            energy = energy + np.sum(x * x, axis=-1)
        return np.sqrt(energy / np.sum(inputs**2, axis=-1))

    rng = np.random.default_rng(0)
    assert response(rng.normal(size=(8, 400))).max() <= gamma
    omegas = np.linspace(0, np.pi, 400)
    assert response(np.cos(omegas[:, None] * np.arange(1500))).max() > 0.95 * gamma


# --------------------------------------------------------------------------------------------
# the experiments, small

SMALL = EnvParams(max_agents=4, num_obstacles=2)
STEPS, EPISODES = 100, 3
# every property below holds for any parameter value and width; small widths keep the programs fast
SMALL_POLICY = dict(
    gnn_hidden=8,
    msg_hidden=8,
    actor_mlp=(16,),
    gru_hidden=16,
    mag_gnn_features=(8, 8),
    lru_states=16,
    lru_out=16,
    ssm_hidden=16,
    mag_out_dim=4,
)


def small_table(variant):
    keep = {
        "nominal": None,
        "topology": {
            "comm_radius": (0.25, 0.5, 2.0),
            "link_drop_prob": (0.1, 0.5, 1.0),
            "link_drop_prob_directed": (0.5,),
        },
        "weights": {"magnitude_gnn": rb.EPSILONS},  # adversarial directions: the direction GNN is not read
        "plant": {"mass": (-0.5, -0.1, 0.1, 0.5), "all": (-0.1, 0.1)},
        "disturbance": {"scale": (3.0, 10.0), "profile": (2.0,)},
    }
    rows = []
    for r in rb.perturbation_table(SMALL, variant, "adversarial"):
        sel = keep[r["group"]]
        if sel is None or any(math.isclose(r["size"], s) for s in sel.get(r["param"], ())):
            rows.append(r)
    return rows


@pytest.fixture(scope="module")
def ours():
    """Ours with adversarial directions (|D| = 1 away from the goal, the worst case Corollary 1
    allows), every perturbation of ``small_table`` in one program."""
    policy = make_policy(PolicyConfig(**SMALL_POLICY), nav.spec(SMALL))
    actor = fast_jit(lambda k: policy.init(k)["actor"])(jax.random.PRNGKey(0))  # inlined: the critic is dropped
    res = rb.measure(
        policy,
        actor,
        SMALL,
        [4],
        STEPS,
        EPISODES,
        jax.random.PRNGKey(1),
        "adversarial",
        small_table("mad_gnn"),
        jit=fast_jit,
    )
    return policy, actor, res


def _rows(res, group=None, param=None):
    return [r for r in res["rows"] if (group is None or r["group"] == group) and (param is None or r["param"] == param)]


def test_the_experiments_data_path_equals_the_scenario_options(ours):
    """``robustness`` sweeps the faults and the model as system parameters: a spec is
    ``EnvParams.replace`` of its fields (a field whose value is None stacks as the plant's), and the
    vmapped program over the stacked leaves runs the episode that ``rollout`` runs on those options,
    written as a user writes them (one key: the same start, noise and link draws)."""
    combined = rb._row(
        "topology",
        "combined",
        0.0,
        "combined",
        {
            "comm_radius": 0.5,
            "link_drop_prob": 0.3,
            "nominal_mass": 1.3 * ENV.mass,
            "nominal_damping": 0.8 * ENV.damping,
            "nominal_sensitivity": 1.1 * ENV.sensitivity,
        },
        static={"link_drop_symmetric": False},
    )["spec"]
    options = dataclasses.replace(
        ENV,
        comm_radius=0.5,
        link_drop_prob=0.3,
        link_drop_symmetric=False,
        nominal_mass=1.3 * ENV.mass,
        nominal_damping=0.8 * ENV.damping,
        nominal_sensitivity=1.1 * ENV.sensitivity,
    )
    assert rb.spec_params(ENV, combined) == options
    leaves = rb.stacked_leaves(ENV, [combined, dict(combined, params={"link_drop_prob": 0.3})])
    np.testing.assert_allclose(leaves["nominal_mass"], [1.3 * ENV.mass, ENV.mass])
    assert sorted(leaves) == sorted(combined["params"])

    policy, actor, res = ours
    rows = small_table("mad_gnn")
    i = [j for j, r in enumerate(rows) if r["label"] == "nominal mass +10%"][0]
    assert [g for g in rb.program_groups(rows) if i in g][0][0] == 0  # swept with the nominal loop and the faults
    written = dataclasses.replace(SMALL, nominal_mass=1.1 * SMALL.mass, episode_length=STEPS)
    assert rb.spec_params(dataclasses.replace(SMALL, episode_length=STEPS), rows[i]["spec"]) == written
    key = jax.random.split(jax.random.PRNGKey(1), EPISODES)[0]  # the fixture's first episode
    act = rb.adversarial_act(policy)

    @fast_jit
    def on_options(key):
        traj, (_, start) = rollout(
            nav.Navigation(),
            written,
            policy,
            {"actor": actor},
            key,
            4,
            act=act,
            extra=lambda s, o: jnp.linalg.norm(nav.error_state(s)),
        )
        return jnp.concatenate([jnp.linalg.norm(nav.error_state(start))[None], traj.extra])

    np.testing.assert_allclose(res["raw"]["e_t"][i, 0], on_options(key), rtol=1e-4, atol=1e-6)


def test_ours_stays_stable_under_every_topology_fault(ours):
    _, _, res = ours
    for r in _rows(res, "topology") + _rows(res, "nominal"):
        print(f"{r['label']}: ||x_T||/||x_0|| max {r['final_ratio_max']:.2g}, ||x||/||w|| max {r['l2_gain_max']:.3g}")
        assert r["finite"] and r["converged_frac"] == 1.0, r["label"]
        assert r["l2_gain_max"] < 20.0, r["label"]


def test_corollary1_holds_under_faults_and_model_error(ours):
    """``||u - u_base||_2 <= sqrt(2) gamma(M) ||w||_2`` with the w the policy saw, for every graph
    (the bound covers every degree) and with model error in w."""
    policy, actor, res = ours
    gamma = float(policy.magnitude_gain_bound({"actor": actor}))
    raw = res["raw"]
    for i, r in enumerate(res["rows"]):  # one team size: summary row i is perturbation i of the raw arrays
        if r["group"] == "weights":
            continue  # other parameters, other bound
        assert (raw["v_norm"][i] <= math.sqrt(2) * gamma * raw["w_seen_norm"][i]).all(), r["label"]


def test_deviation_grows_with_the_perturbation(ours):
    _, _, res = ours
    sw = rb.sweeps(res["rows"], "mad_gnn", 4)
    for name in (
        "radius shrinks",
        "link drops",
        "magnitude_gnn weights",
        "disturbance scale",
        "model mass under",
        "model mass over",
    ):
        devs = [d for _, d in sw[name]]
        print(name, sw[name])
        assert devs[0] == 0.0 and all(b > a for a, b in zip(devs, devs[1:])), name
    mag = dict(sw["magnitude_gnn weights"])
    assert mag[1e-2] > 3 * mag[1e-3]  # it vanishes with the perturbation (about linearly)


def test_theorem2_bound_holds_and_grows_with_eps(ours):
    _, _, res = ours
    rows = sorted(_rows(res, "weights", "magnitude_gnn"), key=lambda r: r["size"])
    for r in rows:
        print(
            f"eps {r['size']:g}: ||x - x_hat|| {r['dev_mean']:.3g} <= bound {r['bound_x_mean']:.3g}; "
            f"||v - v_hat|| {r['dev_v_mean']:.3g} <= {r['bound_v_mean']:.3g}"
        )
        assert r["bound_v_holds"] and r["bound_x_holds"]
        assert r["bound_x_mean"] > r["bound_x_eps0_mean"]
    bounds = [r["bound_x_mean"] for r in rows]
    assert all(b > a for a, b in zip(bounds, bounds[1:]))


def test_model_mismatch_enters_w_and_ours_converges_at_10_percent(ours):
    _, _, res = ours
    plant = _rows(res, "plant")
    assert all(r["model_error_mean"] > 0 for r in plant)
    exact = max(r["model_error_mean"] for r in _rows(res, "topology"))  # exogenous w without mismatch: float
    assert exact < 1e-5 and exact < 1e-4 * min(r["model_error_mean"] for r in plant)  # rounding only
    mass = {r["size"]: r["model_error_mean"] for r in plant if r["param"] == "mass"}
    assert mass[0.5] > mass[0.1] and mass[-0.5] > mass[-0.1]
    for r in plant:
        if abs(r["size"]) <= 0.1 + 1e-9:
            assert r["converged_frac"] == 1.0, r["label"]


def test_disturbance_gain_stays_bounded(ours):
    _, _, res = ours
    for r in _rows(res, "disturbance"):
        assert r["finite"] and r["l2_gain_max"] < 20.0, r["label"]
        if r["param"] == "scale":
            assert r["converged_frac"] == 1.0, r["label"]
    persistent = [r for r in _rows(res, "disturbance") if r["size"] == 2.0 and r["param"] == "profile"][0]
    assert persistent["converged_frac"] == 0.0  # a persistent w keeps the loop away from 0 (bounded, not converged)


# --------------------------------------------------------------------------------------------
# the power grid, small

GRID = pg.PowerGridParams(max_agents=6, substeps=5)  # 5 RK4 substeps: the properties do not need 1e-6 accuracy
GRID_N = 6


def small_grid_table():
    keep = {
        "nominal": None,
        "topology": {"link_drop_prob": (0.1, 0.5, 1.0), "link_drop_prob_directed": (0.5,), "comm_radius": (1.0, 3.0)},
        "weights": {"magnitude_gnn": (1e-2, 1.0)},
        "plant": {"line_trips": (1.0,), "inertia": (-0.1, 0.1), "damping": (-0.5, -0.1, 0.1, 0.5)},
        "disturbance": {"scale": (3.0, 10.0), "profile": (2.0,)},
    }
    rows = []
    for r in rb.perturbation_table(GRID, "mad_gnn", "adversarial"):
        sel = keep[r["group"]]
        if sel is None or any(math.isclose(r["size"], s) for s in sel.get(r["param"], ())):
            rows.append(r)
    return rows


@pytest.fixture(scope="module")
def grid_ours():
    """Ours on a 6-bus synthetic grid with adversarial directions (D = -u_base / |u_base|: power
    injected with the frequency deviation), three programs: the lines graph, the radius graph, one
    line tripped."""
    policy = make_policy(PolicyConfig(**SMALL_POLICY), pg.PowerGrid().spec(GRID))
    actor = fast_jit(lambda k: policy.init(k)["actor"])(jax.random.PRNGKey(0))
    rows = small_grid_table()
    res = rb.measure(
        policy, actor, GRID, [GRID_N], STEPS, EPISODES, jax.random.PRNGKey(1), "adversarial", rows, jit=fast_jit
    )
    return policy, actor, rows, res


def test_grid_ours_converges_under_every_topology_fault(grid_ours):
    _, _, _, res = grid_ours
    sel = _rows(res, "topology") + _rows(res, "nominal")
    assert {r["param"] for r in sel} == {"", "link_drop_prob", "link_drop_prob_directed", "comm_radius"}
    for r in sel:
        print(f"{r['label']}: ||x_T||/||x_0|| max {r['final_ratio_max']:.2g}, ||x||/||w|| max {r['l2_gain_max']:.3g}")
        assert r["finite"] and r["converged_frac"] == 1.0, r["label"]
        assert r["l2_gain_max"] < 50.0, r["label"]
    assert rb.statements(res["rows"], [GRID_N], ["mad_gnn"])["ours stays stable under every topology fault"]["holds"]


def test_grid_corollary1_holds_under_faults_trips_and_model_error(grid_ours):
    """``||u - u_base||_2 <= sqrt(m) gamma(M) ||w||_2`` (m = 1) with the w the policy saw, under every
    graph, with model error and with a tripped line (a persistent residual in w)."""
    policy, actor, rows, res = grid_ours
    gamma = float(policy.magnitude_gain_bound({"actor": actor}))
    raw = res["raw"]
    for i, r in enumerate(rows):
        if r["group"] != "weights":
            assert (raw["v_norm"][i] <= gamma * raw["w_seen_norm"][i]).all(), r["label"]


def test_grid_deviation_grows_with_link_drops_disturbance_and_damping_error(grid_ours):
    _, _, _, res = grid_ours
    sw = rb.sweeps(res["rows"], "mad_gnn", GRID_N)
    assert "radius shrinks" not in sw  # the radius graph is another graph than the nominal lines, no sweep from it
    for name in (
        "link drops",
        "magnitude_gnn weights",
        "disturbance scale",
        "model damping under",
        "model damping over",
    ):
        devs = [d for _, d in sw[name]]
        print(name, sw[name])
        assert devs[0] == 0.0 and all(b > a for a, b in zip(devs, devs[1:])), name


def test_grid_v_bound_holds_for_the_magnitude_weights(grid_ours):
    """Theorem 2's bound on ``||v - v_hat||`` (v = u - u_base, any plant); the grid has no gamma(F)
    here, so no bound on ``||x - x_hat||`` is claimed."""
    _, _, _, res = grid_ours
    rows = sorted(_rows(res, "weights", "magnitude_gnn"), key=lambda r: r["size"])
    assert len(rows) == 2
    for r in rows:
        assert r["bound_v_holds"] and r["bound_v_mean"] > r["bound_v_eps0_mean"] and "bound_x_mean" not in r
    assert rows[1]["bound_v_mean"] > rows[0]["bound_v_mean"]
    assert rb.statements(res["rows"], [GRID_N], ["mad_gnn"])[
        "measured ||v - v_hat|| <= Theorem 2 bound on it (weights)"
    ]["holds"]


def test_grid_line_trips_are_model_error_in_the_plant_only(grid_ours):
    """A tripped line is lost in the plant, not in the model: the graph (the model's lines) and the
    exogenous noise are the nominal loop's, the reconstructed w carries a persistent residual, and
    the loop stays bounded."""
    _, _, rows, res = grid_ours
    i_trip = [i for i, r in enumerate(rows) if r["param"] == "line_trips"][0]
    raw = res["raw"]
    np.testing.assert_array_equal(raw["degree"][i_trip], raw["degree"][0])
    trip = res["rows"][i_trip]
    exact = max(r["model_error_mean"] for r in _rows(res, "topology"))
    assert exact < 1e-5 and trip["model_error_mean"] > 1e3 * exact
    assert trip["finite"] and trip["l2_gain_max"] < 1e3
    inertia = [r for r in _rows(res, "plant", "inertia")]
    assert all(r["model_error_mean"] > 1e3 * exact and r["finite"] for r in inertia)


def test_grid_link_drop_spec_changes_only_the_graph():
    """The spec of ``drop 0.5`` replaces ``link_drop_prob`` and nothing else; with the same key,
    state and action the grid, its states, the disturbance, the rewards and the node features are
    the nominal ones, and the graph is a subgraph of the lines graph that changes from step to step."""
    row = [r for r in rb.perturbation_table(GRID, "mad_gnn") if r["label"] == "drop 0.5"][0]
    faulty = rb.spec_params(GRID, row["spec"])
    changed = [f.name for f in dataclasses.fields(GRID) if getattr(GRID, f.name) != getattr(faulty, f.name)]
    assert changed == ["link_drop_prob"] and faulty.link_drop_prob == 0.5

    @fast_jit
    def run(params, key):  # one program for both values: the physics cannot differ by compilation
        obs, state = pg.reset(key, params, GRID_N)

        def body(c, k):
            u = 0.1 * jax.random.normal(jax.random.fold_in(k, 1), (GRID.max_agents, 1))
            obs, state, r, *_ = pg.step(k, c, u, params)
            return state, (obs, state, r)

        return (obs, state), jax.lax.scan(body, state, jax.random.split(key, 4))[1]

    key = jax.random.PRNGKey(3)
    as_data = lambda p: p.replace(link_drop_prob=jnp.float32(p.link_drop_prob))
    ((o0, s0), (o, s, r)), ((fo0, fs0), (fo, fs, fr)) = jax.device_get(
        (run(as_data(GRID), key), run(as_data(faulty), key))
    )
    jax.tree.map(np.testing.assert_array_equal, (s0, s, r), (fs0, fs, fr))
    kept = []
    for a, b in ((o0, fo0), (o, fo)):
        np.testing.assert_array_equal(a.nodes, b.nodes)
        np.testing.assert_array_equal(a.disturbance, b.disturbance)
        adj, adj_f = np.asarray(a.adj), np.asarray(b.adj)
        assert not (adj_f & ~adj).any()
        np.testing.assert_array_equal(np.asarray(b.edges), np.where(adj_f[..., None], np.asarray(a.edges), 0.0))
        kept.append(adj_f[adj])
    assert 0 < np.concatenate(kept).mean() < 1


def test_grid_vmapped_sweep_equals_per_spec_runs(grid_ours):
    """The programs of ``measure`` (a vmap over the stacked leaves of each static group, their rows
    put back in table order) give every row the episodes of its own parameters run alone."""
    policy, actor, rows, res = grid_ours
    keys = jax.random.split(jax.random.PRNGKey(1), EPISODES)
    setup = rb.SETUPS["power_grid"]
    env = dataclasses.replace(GRID, episode_length=STEPS)
    picked = [i for i, r in enumerate(rows) if r["label"] in ("drop 0.5", "model inertia +10%", "magnitude GNN eps 1")]
    assert len(picked) == 3 and picked[-1] > [i for i, r in enumerate(rows) if r["param"] == "line_trips"][0]
    episode = rb.episode_fn(setup, setup.system, policy, STEPS, "adversarial")
    unit = rb.weight_directions(actor, jax.random.PRNGKey(rb.WEIGHT_DIRECTION_SEED))

    @fast_jit
    def alone(leaves, eps, key):  # one spec, one episode: no vmap anywhere
        p = env.replace(**leaves)
        hat = {"actor": rb.perturb_weights(actor, unit, eps, 0.0)}
        return jnp.linalg.norm(episode(p, hat, key, GRID_N)["e"], axis=(-2, -1))

    for i in picked:
        spec = rows[i]["spec"]
        leaves = {
            k: jnp.float32(spec["params"].get(k, getattr(env, k)))  # one program: the same leaves for each
            for k in ("link_drop_prob", "nominal_inertia_scale")
        }
        for b, key in enumerate(keys):
            e_t = alone(leaves, jnp.float32(spec["eps_magnitude"]), key)
            np.testing.assert_allclose(e_t, res["raw"]["e_t"][i, b], rtol=1e-3, atol=1e-4, err_msg=rows[i]["label"])


def test_a_pole_slip_converges_only_modulo_2pi():
    """Buses resynchronised 2 pi apart are the operating point again: the wrapped norm sees it, the
    error state does not; padded slots are ignored and a real angle error stays."""
    e = np.zeros((3, 6, 2))
    e[0, :4, 0] = [-np.pi, np.pi, -np.pi, np.pi]  # two groups of buses 2 pi apart (about the centre of inertia)
    e[1, :4, 0] = [0.1, -0.1, 0.0, 0.0]
    e[2, 4:, 0] = 5.0  # padded slots of a 4-bus grid
    wrapped = rb._grid_wrapped_norm(e, 4)
    assert wrapped[0] < 1e-9 < np.linalg.norm(e[0]) and wrapped[1] > 0.1 and wrapped[2] == 0.0


def test_a_navigation_run_is_refused_for_the_power_grid(tmp_path, capsys):
    shipped = pathlib.Path(__file__).parents[1] / "experiments" / "checkpoints" / "mad_gnn_n5"
    assert rb.main(["--system", "power_grid", "--run", str(shipped), "--out", str(tmp_path / "out")]) == 2
    assert "'navigation' run" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
