"""The two graph modes of the direction and critic networks (``PolicyConfig.graph``).

``"scene"`` (one message-passing pass per environment): permutation equivariance, invariance to a
shift of the whole world, locality (agent i only hears its communication graph), padding
invariance. ``"ego"`` (InforMARL's per-agent ego graphs): the outputs recorded before the scene
mode existed are reproduced. The dense scene path against the jraph segment reference is in
``tests/test_gnn.py``; the stability tests run in both modes in ``tests/test_stability.py``.
"""

import dataclasses
import functools
import pathlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import navigation as nav
from envs.navigation import EnvParams, observe, reset_to
from mad_gnn.networks import direction_gnn, graph_embeddings
from mad_gnn.policy import PolicyConfig, make_policy
from tests.data import make_ego_regression
from tests.tiny import cut_to, fresh_params

ENV = EnvParams(max_agents=4, num_obstacles=3)
REGRESSION = pathlib.Path(__file__).parent / "data" / "ego_regression.npz"


def scene(seed, n=4, env=ENV):
    """An observation of a random scene with moving agents and a nonzero disturbance."""
    rng = np.random.default_rng(seed)
    agents, goals = rng.uniform(-0.9, 0.9, (n, 2)), rng.uniform(-0.7, 0.7, (n, 2))
    obstacles = rng.uniform(-0.7, 0.7, (env.num_obstacles, 2))
    _, state = reset_to(env, agents, goals, obstacles)
    vel = jnp.zeros((env.max_agents, 2)).at[:n].set(rng.normal(size=(n, 2)) * 0.3)
    w = jnp.zeros((env.max_agents, 4)).at[:n].set(rng.normal(size=(n, 4)) * 0.1)
    return state.replace(agent_vel=vel, disturbance=w)


@pytest.fixture(scope="module")
def scene_policy():
    policy = make_policy(PolicyConfig(graph="scene"), nav.spec(ENV))
    params = fresh_params(policy.config, 0)  # policy.init(PRNGKey(0)), compiled once per worker
    # larger direction means, so the tests compare more than the tiny initial head (gain 0.01)
    head = params["actor"]["direction"]["mean"]
    params["actor"]["direction"]["mean"] = dict(head, kernel=head["kernel"] * 100.0)

    @jax.jit
    def outputs(params, state):
        obs = observe(state, ENV)
        _, out = policy.step(params, policy.initial_carry(), obs)
        return {"mean": out.mean, "magnitude": out.magnitude, "value": policy.value(params, obs)}

    return policy, params, outputs


def test_scene_mode_is_permutation_equivariant(scene_policy):
    """Relabelling the agents (with their goals) permutes every per-agent output; relabelling the
    obstacles changes nothing."""
    _, params, outputs = scene_policy
    state = scene(0)
    base = outputs(params, state)
    assert np.abs(np.asarray(base["mean"])).max() > 1e-2  # the test compares real outputs
    perm = np.array([2, 0, 3, 1])
    permuted = state.replace(
        agent_pos=state.agent_pos[perm],
        agent_vel=state.agent_vel[perm],
        goal_pos=state.goal_pos[perm],
        disturbance=state.disturbance[perm],
    )
    out = outputs(params, permuted)
    for k in base:
        np.testing.assert_allclose(out[k], np.asarray(base[k])[perm], rtol=1e-5, atol=1e-5, err_msg=k)
    shuffled = outputs(params, state.replace(obstacle_pos=state.obstacle_pos[::-1]))
    for k in base:
        np.testing.assert_allclose(shuffled[k], base[k], rtol=1e-5, atol=1e-5, err_msg=k)


def test_scene_gnn_and_critic_are_invariant_to_a_shift_of_the_world(scene_policy):
    """Messages read the sender in the receiver's frame, so the graph network (and the critic,
    which reads only it) does not see where the world is. The actor also reads the agent's own
    absolute position (``concat_agent_obs``, as InforMARL), so its invariance is tested without it."""
    policy, params, outputs = scene_policy
    state = scene(1)
    shift = jnp.array([0.37, -0.21])
    moved = state.replace(
        agent_pos=state.agent_pos + shift, goal_pos=state.goal_pos + shift, obstacle_pos=state.obstacle_pos + shift
    )

    class Embed(nn.Module):
        @nn.compact
        def __call__(self, obs):
            return graph_embeddings(direction_gnn(policy.config, policy.spec, "gnn"), "scene", obs)

    embed = jax.jit(lambda s: Embed().apply({"params": params["critic"]}, observe(s, ENV)))
    np.testing.assert_allclose(embed(moved), embed(state), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(outputs(params, moved)["value"], outputs(params, state)["value"], rtol=1e-4, atol=1e-5)
    blind = make_policy(PolicyConfig(graph="scene", concat_agent_obs=False), nav.spec(ENV))
    # the scene policy's parameters without the direction MLP's weights on the agent's own observation
    p = cut_to(fresh_params(PolicyConfig(graph="scene"), 3), jax.eval_shape(blind.init, jax.random.PRNGKey(3)))
    mean = jax.jit(lambda s: blind.step(p, blind.initial_carry(), observe(s, ENV))[1].mean)
    means = [mean(s) for s in (state, moved)]
    np.testing.assert_allclose(means[1], means[0], rtol=1e-4, atol=1e-6)


def test_scene_mode_only_hears_the_communication_graph(scene_policy):
    """Two clusters farther apart than the communication radius: moving the far cluster's entities
    (within it) leaves the near agents' outputs unchanged, since no message crosses the gap."""
    _, params, outputs = scene_policy
    env = dataclasses.replace(ENV, comm_radius=0.5)
    near = np.array([[-0.9, -0.9], [-0.8, -0.9]])
    far = np.array([[0.6, 0.6], [0.7, 0.5]])
    goals = np.concatenate([near + 0.05, far - 0.05])
    _, state = reset_to(env, np.concatenate([near, far]), goals, np.array([[-0.85, -0.75], [0.8, 0.8], [0.5, 0.8]]))
    moved = state.replace(
        agent_pos=state.agent_pos.at[2:].add(jnp.array([0.1, -0.05])),
        obstacle_pos=state.obstacle_pos.at[1].add(jnp.array([-0.1, 0.05])),
    )
    policy = make_policy(PolicyConfig(graph="scene"), nav.spec(env))
    step = jax.jit(lambda s: policy.step(params, policy.initial_carry(), observe(s, env))[1].mean)
    a, b = np.asarray(step(state)), np.asarray(step(moved))
    np.testing.assert_array_equal(a[:2], b[:2])  # bit for bit: nothing reaches them
    assert np.abs(a[2:] - b[2:]).max() > 1e-4  # while the far agents do react


@pytest.mark.parametrize("graph", ["scene", "ego"])
def test_padded_env_equals_unpadded_env(graph):
    """The same 3-agent scene in a 3-slot and a 5-slot environment gives the same actions,
    magnitudes, log-probabilities and values."""
    big, small = dataclasses.replace(ENV, max_agents=5), dataclasses.replace(ENV, max_agents=3)
    state = scene(2, n=3, env=big)
    _, small_state = reset_to(small, state.agent_pos[:3], state.goal_pos[:3], state.obstacle_pos)
    small_state = small_state.replace(agent_vel=state.agent_vel[:3], disturbance=state.disturbance[:3])
    cfg = PolicyConfig(graph=graph)
    pol_big, pol_small = make_policy(cfg, nav.spec(big)), make_policy(cfg, nav.spec(small))
    params = fresh_params(cfg, 4)

    def run(pol, env, s):
        def f(s):
            obs = observe(s, env)
            _, rec = pol.act(
                params,
                pol.initial_carry(),
                obs.replace(t=jnp.ones((), jnp.int32)),
                jax.random.PRNGKey(5),
                deterministic=True,
            )
            return rec, pol.value(params, obs)

        return jax.jit(f)(s)

    (r_big, v_big), (r_small, v_small) = run(pol_big, big, state), run(pol_small, small, small_state)
    np.testing.assert_allclose(r_big.action[:3], r_small.action, atol=1e-5)
    np.testing.assert_allclose(r_big.magnitude[:3], r_small.magnitude, atol=1e-6)
    np.testing.assert_allclose(r_big.log_prob[:3], r_small.log_prob, atol=1e-4)
    np.testing.assert_allclose(v_big[:3], v_small, atol=1e-5)
    assert (np.asarray(r_big.action[3:]) == 0).all() and (np.asarray(v_big[3:]) == 0).all()


@pytest.mark.parametrize("variant", ["mad_gnn", "no_stability"])
def test_ego_mode_reproduces_the_outputs_recorded_before_the_scene_mode(variant, monkeypatch):
    """``tests/data/ego_regression.npz`` was recorded at commit 94bdf0d, before the scene mode and
    the networks' refactoring: the same parameters and episode give the same actions, log-probs,
    means, magnitudes and values up to float32 rounding (the layer norm's variance is now
    computed in two passes, which moves results by a few ulps)."""
    want = np.load(REGRESSION)
    monkeypatch.setattr(make_ego_regression, "PolicyConfig", functools.partial(PolicyConfig, graph="ego"))
    got = make_ego_regression.record(variant, jit=True)
    assert set(got) == {k for k in want.files if k.startswith(variant + "/")}
    for k, v in got.items():
        np.testing.assert_allclose(v, want[k], rtol=2e-5, atol=2e-6, err_msg=k)


@pytest.mark.parametrize("variant", ["mad_gnn", "mlp_critic"])
def test_critic_time_input_is_the_only_difference(variant):
    """``policy.critic_time`` adds ``t / T`` to the critic's input: the value then depends on t,
    without it the same observation at another t has the same value."""
    state = scene(3)
    values = {}
    for timed in (True, False):
        pol = make_policy(PolicyConfig(variant=variant, critic_time=timed), nav.spec(ENV))
        if timed:  # the default critic (mad_gnn's from the init compiled once per worker)
            critic = (
                fresh_params(pol.config, 6)["critic"]
                if variant == "mad_gnn"
                else jax.jit(pol.critic_module.init)(jax.random.PRNGKey(6), observe(state, ENV))["params"]
            )
        else:  # the same critic without its weights on t / T
            critic = cut_to(
                critic, jax.eval_shape(pol.critic_module.init, jax.random.PRNGKey(6), observe(state, ENV))["params"]
            )
        params = {"critic": critic}
        value = jax.jit(lambda s, t: pol.value(params, observe(s, ENV).replace(t=t)))
        values[timed] = [np.asarray(value(state, jnp.asarray(t, jnp.int32))) for t in (0, 12, 24)]
    np.testing.assert_array_equal(values[False][0], values[False][2])
    assert np.abs(values[True][0] - values[True][2]).max() > 1e-4


def test_critic_layer_norm_normalises_the_mlp_input_and_leaves_the_actor_alone():
    """``policy.critic_layer_norm``: LayerNorm on the critic MLP's input and hidden layers (the
    original's MLPs). It adds only the norms' parameters, masks padded agents, and makes the MLP
    blind to a common scale of its input, so GNN embeddings of scale ~5 cannot swamp t / T."""
    obs = observe(scene(3), ENV)
    plain, normed = (
        make_policy(PolicyConfig(critic_layer_norm=ln, critic_time=True), nav.spec(ENV)) for ln in (False, True)
    )
    assert normed.config == PolicyConfig()  # its critic is the default one, initialised once per worker
    c0 = jax.eval_shape(plain.critic_module.init, jax.random.PRNGKey(0), obs)["params"]
    c1 = fresh_params(normed.config, 0)["critic"]
    assert set(c1["mlp"]) == set(c0["mlp"]) | {"norm_in", "norm_0", "norm_1"}
    assert jax.tree.structure(c0["gnn"]) == jax.tree.structure(c1["gnn"])
    v = np.asarray(jax.jit(normed.critic_module.apply)({"params": c1}, obs))
    assert np.isfinite(v).all() and np.all(v[~np.asarray(obs.agent_mask)] == 0)
    from mad_gnn.networks import MLP

    x = jax.random.normal(jax.random.PRNGKey(1), (4, 33))
    mlp = MLP((64, 64), layer_norm=True)
    p = mlp.init(jax.random.PRNGKey(2), x)
    np.testing.assert_allclose(mlp.apply(p, 7.0 * x), mlp.apply(p, x), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("variant", ["mad_gnn", "no_stability"])
def test_neighbour_lists_give_the_dense_policy(variant):
    """A scene given as neighbour lists (``GraphObs.neighbours``, K = E - 1: every graph fits) gives
    the actor's mean and magnitude and the critic's values of the dense graph, to float32 rounding."""
    from envs.neighbours import from_adjacency

    policy = make_policy(PolicyConfig(variant=variant), nav.spec(ENV))
    params = fresh_params(policy.config, 1)

    @jax.jit
    def both(params, state):
        obs = observe(state, ENV)
        e = obs.node_mask.shape[0]
        lists = obs.replace(neighbours=from_adjacency(obs.adj, obs.edges, e - 1))
        run = lambda o: (policy.step(params, policy.initial_carry(), o)[1], policy.value(params, o))
        return run(obs), run(lists)

    for seed in range(3):
        (dense, v_dense), (sparse, v_sparse) = both(params, scene(seed))
        for a, b in ((dense.mean, sparse.mean), (dense.magnitude, sparse.magnitude), (v_dense, v_sparse)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=2e-5, rtol=2e-5)


def test_navigation_neighbour_lists_from_the_cell_list_give_the_dense_policy():
    """Navigation's own neighbour lists (``neighbour_capacity``: a cell list, nearest first) hold the
    whole graph at K = E - 1, and the policy on them equals the dense one."""
    lists_env = ENV.replace(neighbour_capacity=2 * ENV.max_agents + ENV.num_obstacles - 1)
    policy = make_policy(PolicyConfig(), nav.spec(ENV))
    params = fresh_params(policy.config, 2)

    @jax.jit
    def both(params, state):
        run = lambda o: (policy.step(params, policy.initial_carry(), o)[1], policy.value(params, o))
        lists = observe(state, lists_env)
        return run(observe(state, ENV)), run(lists), lists.neighbours

    for seed in range(3):
        (dense, v_dense), (sparse, v_sparse), nb = both(params, scene(seed))
        assert int(nb.overflow.sum()) == 0
        for a, b in ((dense.mean, sparse.mean), (dense.magnitude, sparse.magnitude), (v_dense, v_sparse)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), atol=2e-5, rtol=2e-5)
