"""experiments/paper/power_grid.py on a tiny fake run: freshly initialised ours and no-stability
(3 seeds, vmapped), small synthetic grids, a hand-written metrics.jsonl.

What matters: the droop row is the base controller alone, the LQR row is the LQR of
``envs.power_grid`` and beats droop where the grid is linear, ours converges under every fault
the guarantee covers (whatever its direction does), the rows are the same episodes for every
controller, and the report is written.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import power_grid as pg
from experiments.paper import power_grid as R
from mad_gnn.policy import PolicyConfig, make_policy
from mad_gnn.rollout import NO_POLICY, rollout

N = 5
# 50 steps of 0.1 s (4 RK4 substeps each): the base controller's error falls to ~1% of the initial
# one, so convergence is measurable. Deviations a tenth of the defaults': the linearised grid is the
# grid, where the LQR is optimal for the reward's cost (convergence ratios do not depend on the scale)
ENV = pg.PowerGridParams(
    max_agents=N, episode_length=50, substeps=4, init_angle_std=0.01, init_impulse_std=0.01, disturbance_std=0.001
)
SEEDS = 3
EPISODES = 4


def fresh_run(variant: str, **policy):
    """A fake run of ``variant``: ``SEEDS`` fresh initialisations, as ``load_variant`` returns them."""
    pcfg = PolicyConfig(variant=variant, **policy)
    pol = make_policy(pcfg, R.SYSTEM.spec(ENV))
    params = jax.jit(jax.vmap(pol.init))(jax.random.split(jax.random.PRNGKey(0), SEEDS))
    return {
        "run": f"fresh {variant}",
        "variant": variant,
        "pcfg": pcfg,
        "params": {"actor": params["actor"]},
        "update": 0,
        "env_steps": 0,
        "total_env_steps": 0,
        "seeds": SEEDS,
        "train_n": N,
    }


@pytest.fixture(scope="module")
def ours_run():
    """Ours with a direction far from 0 (a mean head 100x the default's initial gain): the guarantee
    holds whatever the direction is, and a near-zero one would only test the base controller.
    A fixture, not a module constant: collection (in every xdist worker) compiles nothing."""
    return fresh_run("mad_gnn", mean_init_gain=1.0)


def test_droop_acts_u_base_and_lqr_is_the_envs_lqr():
    env = dataclasses.replace(ENV, episode_length=4)
    key = jax.random.PRNGKey(5)
    lqr = R.REFERENCES["lqr"]

    @jax.jit
    def go(key):
        traj, (obs0, s0) = rollout(
            R.SYSTEM,
            env,
            NO_POLICY,
            {},
            key,
            4,
            controller=lambda s: R.SYSTEM.base_controller(s, env),
            extra=lambda s, o: s,
        )
        gain = lqr.setup(None, s0, env)
        return traj, s0, gain, pg.lqr_gain(s0, env), lqr.act(gain, s0, env), R.reset_state(key, env, 4)

    traj, s0, gain, gain_ref, lqr_u, s_again = go(key)
    states = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b[:-1]]), s0, traj.extra)  # x_0 .. x_{T-1}
    u_base = jax.vmap(lambda s: pg.base_controller(s, env))(states)
    np.testing.assert_array_equal(traj.record.action, traj.obs.u_base)
    np.testing.assert_allclose(traj.record.action, u_base, rtol=1e-6, atol=1e-9)
    assert np.abs(u_base[:, :4]).max() > 0 and np.all(u_base[:, 4:] == 0)  # active buses act, the padded one not
    assert set(R.REFERENCES) == {"lqr", "monotone"} and R.REFERENCES["monotone"].fit is not None
    np.testing.assert_allclose(gain, gain_ref, rtol=1e-6, atol=1e-9)  # the grid's lqr is pg.lqr_gain at the reset ...
    np.testing.assert_allclose(lqr_u, pg.lqr_action(s0, env, gain_ref), rtol=1e-6, atol=1e-9)  # ... and lqr_action
    np.testing.assert_array_equal(s_again.delta, s0.delta)  # reset_state is rollout's start


@pytest.fixture(scope="module")
def table(ours_run):
    return R.comparison({"mad_gnn": ours_run}, ENV, [N], lambda n: EPISODES, 0, log=lambda s: None)


def test_comparison_rows_and_lqr_beats_droop(table):
    by = {r["controller"]: r for r in table}
    assert list(by) == ["mad_gnn", "droop", "lqr"]
    for r in table:
        assert r["N"] == N and r["episodes"] == EPISODES and r["instance"] == "synthetic"
        assert all(np.isfinite(r[k]) for k in ("return_mean", "max_freq_dev_hz", "final_error_norm", "error_ratio"))
    assert by["mad_gnn"]["seeds"] == SEEDS and len(set(by["mad_gnn"]["per_seed_return"])) == SEEDS
    assert by["droop"]["seeds"] == 1 and by["droop"]["return_std_seeds"] == 0.0
    # the same episodes for every row: the initial error depends on the grid and the start only
    e0 = [r["initial_error_norm"] for r in table]
    assert max(e0) - min(e0) < 1e-5 * e0[0]
    assert by["droop"]["converged"] == 1.0 and by["lqr"]["converged"] == 1.0
    # the LQR, optimal for the reward's cost on the linearised grid, costs at least 20% less than droop
    assert by["lqr"]["return_mean"] > 0.8 * by["droop"]["return_mean"]  # returns are negative
    assert by["lqr"]["max_freq_dev_hz"] < by["droop"]["max_freq_dev_hz"]


def test_ours_converges_under_every_link_fault(table, ours_run):
    """Corollary 1 holds on every communication graph: with link drops up to every link down, every
    episode of every seed of ours ends below ``CONVERGED`` of its initial error, whatever its
    direction (one program, vmapped over the values, with the model mismatch beside them). The
    model's inertia off (w then carries model error: not exogenous) and line trips (a residual that
    never vanishes: w not in l_p) are outside Corollary 1's hypothesis; the trips' row is droop's
    (the plant pre-stabilised), which converges."""
    leaf = [c for c in R.fault_cases() if c["instance"] == "synthetic" and not c["static"]]
    assert [c["fault"] for c in leaf] == ["nominal"] + ["link_drop_prob"] * 3 + ["nominal_inertia_scale"] * 2
    rows = R.faults({"mad_gnn": ours_run}, ENV, EPISODES, n=N, cases=leaf, log=lambda s: None, reuse=table)
    by = {(r["label"], r["controller"]): r for r in rows}
    assert len(rows) == len(leaf) + 1 and ("nominal", "droop") in by  # droop's nominal row reused
    assert (
        by[("nominal", "droop")]["return_mean"] == next(r for r in table if r["controller"] == "droop")["return_mean"]
    )
    for c in leaf:
        r = by[(c["label"], "mad_gnn")]
        assert np.isfinite(r["error_ratio"]) and r["episodes"] == EPISODES and r["seeds"] == SEEDS
        if c["fault"] in ("nominal", "link_drop_prob"):
            assert r["converged"] == 1.0 and r["error_ratio_max"] < R.CONVERGED, r
    # the vmapped nominal is the comparison's episode set, through the traced-parameter path
    ours = next(r for r in table if r["controller"] == "mad_gnn")
    assert by[("nominal", "mad_gnn")]["return_mean"] == pytest.approx(ours["return_mean"], rel=1e-4)
    # the drops change what ours does (its magnitude GNN reads the graph), not the episode's start
    assert by[("link drops 1", "mad_gnn")]["return_mean"] != by[("nominal", "mad_gnn")]["return_mean"]
    assert by[("link drops 1", "mad_gnn")]["initial_error_norm"] == pytest.approx(ours["initial_error_norm"], rel=1e-6)
    trip = [c for c in R.fault_cases() if c["label"] == "1 line trip(s)"]
    (row,) = R.faults({}, ENV, EPISODES, n=N, cases=trip, log=lambda s: None)
    assert row["controller"] == "droop" and row["converged"] == 1.0


def test_training_curve_and_report(tmp_path, table, ours_run):
    run = tmp_path / "run"
    run.mkdir()
    lines = []
    for u in (1, 2, 3):
        for s in range(SEEDS):
            lines.append(
                json.dumps(
                    {
                        "update": u,
                        "seed": s,
                        "env_steps": 6400 * u,
                        "episode_return": -100.0 + 10 * u + s,
                        "wall_time": 1.0,
                    }
                )
            )
    lines.append(json.dumps({"update": 2, "seed": 0, "env_steps": 12800, "episode_return": -50.0, "wall_time": 2.0}))
    lines.append(json.dumps({"update": 4, "seed": 0, "env_steps": 25600, "episode_return": 0.0}))  # seeds 1, 2 missing
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n" + '{"update": 5, "se')  # the last line cut short
    c = R.training_curve(run)
    assert c["update"] == [1, 2, 3] and c["env_steps"] == [6400, 12800, 19200]
    assert c["episode_return"][1] == [-50.0, -79.0, -78.0]  # the re-logged update 2 of seed 0 wins
    R.plot_training({"mad_gnn": c, "no_stability": c}, tmp_path / "curves.png", {"droop": -60.0, "lqr": -40.0})
    assert (tmp_path / "curves.png").stat().st_size > 0
    result = {
        "date": "2026-01-01",
        "machine": {"cpu_count": 2, "processor": "x86_64", "platform": "cpu", "jax": "0", "python": "3"},
        "wall_s": 1.0,
        "fault_episodes": 4,
        "runs": {
            v: {k: r[k] for k in ("run", "update", "env_steps", "total_env_steps", "seeds", "train_n")}
            for v, r in (("mad_gnn", ours_run), ("no_stability", ours_run))
        },
        "comparison": table,
        "faults": [],
    }
    md = R.markdown(result)
    assert f"| synthetic | {N} | {EPISODES} | centralized LQR |" in md and "2026-01-01" in md


def test_wrapped_norm_forgives_a_pole_slip():
    e = jnp.array([[0.1, 0.01], [-0.04, 0.0], [-0.06, 0.02], [0.0, 0.0]])  # angles with zero mean; slot 3 padded
    mask = jnp.array([True, True, True, False])
    slipped = e.at[1, 0].add(2 * jnp.pi)
    assert float(R.wrapped_norm(e, mask)) == pytest.approx(float(jnp.linalg.norm(e)), rel=1e-5)
    assert float(R.wrapped_norm(slipped, mask)) == pytest.approx(float(jnp.linalg.norm(e)), rel=1e-4)
    assert float(jnp.linalg.norm(slipped)) > 6
