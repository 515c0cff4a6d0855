"""The paper's report: curves over seeds, the ablation table beside the paper's numbers (no training)."""

import pathlib
import shutil

import numpy as np
import pytest

from experiments.paper.report import PAPER_TABLE1, curve, smooth, tables
from mad_gnn.evaluate import summarize_seeds

SHIPPED_RUN = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "checkpoints" / "mad_gnn_n5"


def test_curve_is_mean_and_std_over_seeds_per_env_step():
    rows = [{"env_steps": s, "seed": k, "episode_return": float(s + 10 * k)} for s in (800, 1600) for k in range(3)]
    steps, mean, std = curve(rows)
    np.testing.assert_array_equal(steps, [800, 1600])
    np.testing.assert_allclose(mean, [810.0, 1610.0])
    np.testing.assert_allclose(std, np.std([0.0, 10.0, 20.0]))


def test_smooth_is_a_trailing_mean():
    np.testing.assert_allclose(smooth(np.array([1.0, 3.0, 5.0, 7.0]), 2), [1.0, 2.0, 4.0, 6.0])
    np.testing.assert_array_equal(smooth(np.array([1.0, 2.0]), 1), [1.0, 2.0])


def test_summary_spreads_over_training_seeds_and_table_marks_na():
    per_seed = [
        {5: {"episodes": 100, "return_mean": m, "return_std": 1.0, "goal_reach_rate": 0.5, "collisions_per_agent": 0.1}}
        for m in (10.0, 20.0)
    ]
    row = summarize_seeds(per_seed, 5)
    assert row["return_mean"] == 15.0 and row["return_std_seeds"] == 5.0 and row["return_per_agent"] == 3.0
    text = tables({"centralized_actor": {"rows": [row]}}, {})
    protocol, ours = [
        [c.strip() for c in ln.strip("|").split("|")]
        for ln in text.splitlines()
        if ln.startswith("| centralized actor |")
    ][:2]  # Table 1 twice, then goal reach
    assert protocol[1] == "10.00" and protocol[2] == protocol[3] == "N/A"  # training seed 0
    cells = ours
    assert cells[1] == "15.00 ± 5.00" and cells[2] == cells[3] == "N/A"
    assert cells[4] == f"{PAPER_TABLE1['centralized_actor'][5]:.3f}" and cells[5] == "N/A"


def _rows(updates, seeds, start=0.0):
    return [
        {
            "update": u,
            "seed": s,
            "env_steps": 3200 * u,
            "wall_time": 10.0 * u + s,
            "episode_return": start + u + 0.5 * s,
            "goal_reach_rate": 0.1 * s,
        }
        for u in updates
        for s in range(seeds)
    ]


def test_compact_curves_keep_what_fig2_draws():
    from experiments.paper.curves import compact_curve, expand_curve

    rows = _rows([1, 2, 3], 2) + [{**_rows([4], 1)[0]}]  # update 4 has one seed only: a segment in flight
    c = compact_curve(rows, "somewhere")
    assert c["update"] == [1, 2, 3] and c["seeds"] == 2 and c["wall_time"] == [11.0, 21.0, 31.0]
    back = expand_curve(c)
    for key in ("episode_return", "goal_reach_rate"):
        got, want = curve(back, key), curve([r for r in rows if r["update"] <= 3], key)
        for g, w in zip(got, want):
            np.testing.assert_allclose(g, w, rtol=1e-3)


def test_paper_targets_fall_back_to_what_the_repository_ships(tmp_path, capsys):
    """A variant without a paper run resolves to its shipped checkpoint; Fig. 2 is drawn from the
    compact curves that an earlier report kept; a run with metrics replaces them."""
    import json

    from experiments.paper import report as paper_report
    from experiments.paper import runs as paper

    empty = tmp_path / "no_runs"
    assert paper.resolve(empty, "mad_gnn", log=lambda _: None) == paper.SHIPPED / "mad_gnn_n5"
    with pytest.MonkeyPatch.context() as mp:  # every variant is shipped: a clone without one
        mp.setattr(paper, "SHIPPED", tmp_path / "nothing_shipped")
        assert paper.resolve(empty, "mlp_critic", log=lambda _: None) is None
    with pytest.raises(ValueError, match="variant must be one of"):
        paper.resolve(empty, "mad")
    run = tmp_path / "runs" / "paper_mad_gnn_n5_s5"
    (run / "checkpoints" / "5").mkdir(parents=True)
    assert paper.resolve(tmp_path / "runs", "mad_gnn") == run

    out = tmp_path / "results"
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in _rows(range(1, 11), 3)))
    assert paper_report.main(["--runs-dir", str(tmp_path / "runs"), "--out", str(out)]) == 0
    kept = json.loads((out / "paper_curves.json").read_text())
    assert list(kept) == ["mad_gnn"] and kept["mad_gnn"]["update"] == list(range(1, 11))
    first = json.loads((out / "training.json").read_text())["mad_gnn"]
    capsys.readouterr()
    assert paper_report.main(["--runs-dir", str(empty), "--out", str(out)]) == 0
    assert "uses the shipped curve" in capsys.readouterr().out
    again = json.loads((out / "training.json").read_text())["mad_gnn"]
    assert again["updates"] == first["updates"] == 10 and again["seeds"] == 3
    assert again == first  # the run and its kept curve give the same summary, source included
    assert (out / "fig_training.png").stat().st_size > 0


def test_the_report_rebuilt_from_the_shipped_inputs_leaves_the_tracked_results_unchanged(tmp_path):
    """A fresh clone has no paper runs: ``experiments.paper.report`` then reads the shipped curves
    and evaluations, and must write the tables and training summary that the repository ships,
    naming no machine's paths."""
    from experiments.common import RESULTS
    from experiments.paper import report as paper_report
    from experiments.paper.runs import VARIANTS

    out = tmp_path / "out"
    out.mkdir()
    for name in ["paper_curves.json"] + [f"eval_{v}.json" for v in VARIANTS]:
        if (RESULTS / name).exists():
            shutil.copy(RESULTS / name, out / name)
    assert paper_report.main(["--runs-dir", str(tmp_path / "no_runs"), "--out", str(out)]) == 0
    for name in ("tables.md", "training.json"):
        text = (out / name).read_text()
        assert text == (RESULTS / name).read_text(), f"{name} rebuilt from the shipped inputs differs"
        assert str(tmp_path) not in text and "/home/" not in text and "/root/" not in text


def test_table1_is_reported_with_both_protocols_and_the_bar():
    """The paper's protocol reads training seed 0; ours the mean over seeds. The bar: ours at or
    above the paper's number and above every ablation evaluated."""

    def row(n, per_seed):
        return summarize_seeds(
            [
                {
                    n: {
                        "episodes": 100,
                        "return_mean": m,
                        "return_std": 1.0,
                        "goal_reach_rate": 1.0,
                        "collisions_per_agent": 0.5,
                    }
                }
                for m in per_seed
            ],
            n,
        )

    evals = {
        "mad_gnn": {"rows": [row(5, [300.0, 250.0]), row(7, [300.0, 320.0])], "num_seeds": 2, "env_steps": 2e6},
        "no_stability": {"rows": [row(5, [200.0, 260.0]), row(7, [380.0, 300.0])], "source": "shipped"},
    }
    text = tables(evals, {})
    protocol, ours = text.split("Ours: the mean")[0], text.split("Ours: the mean")[1].split("## Goal")[0]
    assert "| ours (MAD-GNN) | 300.00 | 300.00 | N/A |" in protocol
    assert "- N=5: ours 300.0 meets the bar" in protocol
    assert "- N=7: ours 300.0 falls short of the bar" in protocol and "no stability 380.0: at or above ours" in protocol
    # a bar judged against ablations that are missing or short of ours' budget says so
    assert "provisional: no stability at 0.00M, centralized actor not evaluated, MLP critic not evaluated" in protocol
    n7 = next(ln for ln in protocol.splitlines() if ln.startswith("- N=7"))
    assert "centralized actor" not in n7  # N/A in the paper: its actor is sized for N=5
    assert "| ours (MAD-GNN) | 275.00 ± 25.00 | 310.00 ± 10.00 | N/A |" in ours
    assert "- N=5: ours 275.0 meets the bar" in ours and "- N=7: ours 310.0 falls short" in ours
    assert "shipped checkpoint" in protocol
    full = {
        v: {"rows": [row(5, [100.0, 100.0])], "env_steps": 2e6}
        for v in ("no_stability", "centralized_actor", "mlp_critic")
    }
    bar = tables({"mad_gnn": evals["mad_gnn"], **full}, {}).split("Ours: the mean")[0]
    line = next(ln for ln in bar.splitlines() if ln.startswith("- N=5"))
    assert (
        "meets the bar" in line and "MLP critic 100.0 at 2.00M steps: below ours" in line and "provisional" not in line
    )


def test_paper_status_reports_progress_pace_reference_and_whether_a_run_trains_now(tmp_path):
    """``python -m experiments.paper.runs status``: updates of the budget, the mean and range over seeds,
    the reference at the same steps, the median pace over segments (a paused segment does not
    count), and "training now" read from the sweep's lock without taking it."""
    import fcntl
    import json

    from experiments.paper import runs as paper
    from experiments.paper.reference import at, reference_curves
    from mad_gnn import checkpoint as ckpt
    from tests.tiny import tiny

    run = tmp_path / paper.run_name("mad_gnn")
    config = tiny(total_env_steps=8 * 25 * 10, num_seeds=2)  # 10 updates
    ckpt.write_config(run, config)
    walls = {2: 20.0, 4: 40.0, 6: 400.0, 8: 420.0}  # segments of 2 updates, 10 s each; one paused 360 s
    rows = [
        {
            "update": u,
            "seed": s,
            "env_steps": 200 * u,
            "episode_return": 10.0 * u + s,
            "wall_time": walls[u + u % 2],
            "nonfinite": u == 7 and s == 1,
        }
        for u in range(1, 9)
        for s in range(2)
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    parked = tmp_path / "parked" / paper.run_name("no_stability") / "checkpoints" / "40"
    parked.mkdir(parents=True)  # what survives the machine: a parked copy, here of a run not in tmp_path
    (tmp_path / "shipped" / "no_stability_n5" / "checkpoints" / "625").mkdir(parents=True)
    got = {
        r["variant"]: r
        for r in paper.status(
            tmp_path, ["mad_gnn", "no_stability"], parked=tmp_path / "parked", shipped=tmp_path / "shipped"
        )
    }
    mad = got["mad_gnn"]
    assert (mad["update"], mad["budget"], mad["env_steps"]) == (8, 10, 1600)
    assert (mad["return_mean"], mad["return_min"], mad["return_max"]) == (80.5, 80.0, 81.0)
    assert mad["s_per_update"] == 10.0 and mad["hours_left"] == 2 * 10.0 / 3600 and mad["nonfinite"] == 1
    want = np.mean([at(s, r, 1600) for s, r in reference_curves("mad_gnn").values()])
    assert mad["reference"] == pytest.approx(want)
    assert mad["training"] is False and mad["parked"] is None
    assert got["no_stability"] == {**got["no_stability"], "update": 0, "training": False, "parked": 40, "shipped": 625}
    with open(paper.lock_path(tmp_path, "mad_gnn"), "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as experiments/paper/sweep_cpu.sh holds it
        assert paper.status(tmp_path, ["mad_gnn"])[0]["training"] is True
    assert paper.status(tmp_path, ["mad_gnn"])[0]["training"] is False
    text = paper.format_status(list(got.values()))
    assert "| mad_gnn | 8 / 10 (no checkpoint) | 0.00M |" in text
    assert (
        "+80.5 (+80 to +81), 1 non-finite seed-updates" in text
        and "| no_stability | no run here; shipped at update 625 |" in text
    )
    assert text.splitlines()[2].endswith("| no |") and text.splitlines()[3].endswith("| update 40 |")


def test_a_probe_run_is_parked_and_put_back_by_name_beside_the_paper_runs(tmp_path):
    """``paper park --runs NAME`` keeps a run that is not one of the paper's (a probe) in the
    repository too; ``unpark --runs NAME`` puts it back, never over a newer copy. A name that is not
    a run directory's is refused before anything is written."""
    import json

    from experiments.paper import runs as paper

    runs, parked, fresh = tmp_path / "runs", tmp_path / "parked", tmp_path / "fresh"
    probe = runs / "p_probe"
    shutil.copytree(SHIPPED_RUN, probe)  # a real run: the copy verifies its checkpoint (update 625)
    quiet = lambda _: None  # noqa: E731
    assert paper.park(runs, parked=parked, log=quiet) == []  # the paper's runs alone: the probe is not one
    assert paper.park(runs, parked=parked, log=quiet, runs=["p_probe"]) == [parked / "p_probe"]
    assert paper.saved_steps(parked / "p_probe") == [625]
    assert [json.loads(r)["update"] for r in (parked / "p_probe" / "metrics.jsonl").open()] == list(range(1, 626))
    assert paper.unpark(fresh, parked=parked, log=quiet, runs=["p_probe"]) == [fresh / "p_probe"]
    data = "checkpoints/625/default/manifest.ocdbt"
    assert (fresh / "p_probe" / data).read_bytes() == (probe / data).read_bytes()
    (fresh / "p_probe" / "checkpoints" / "630").mkdir()  # it trains on past its parked copy
    assert paper.unpark(fresh, parked=parked, log=quiet, runs=["p_probe"]) == []
    assert paper.saved_steps(fresh / "p_probe") == [625, 630]
    for bad in ("../p_probe", ".hidden", ""):
        with pytest.raises(ValueError, match="--runs"):
            paper.park(runs, parked=parked, log=quiet, runs=[bad])
    assert sorted(p.name for p in parked.iterdir()) == ["p_probe"]


def test_park_leaves_a_run_that_is_finished_shipped_and_evaluated(tmp_path):
    """A finished paper run is parked while its evaluation is still to come (the next machine may
    lose it), and not once its seed 0 is shipped and its 5-seed evaluation written."""
    import json

    from experiments.paper import runs as paper

    runs, parked, shipped, results = (tmp_path / d for d in ("runs", "parked", "shipped", "results"))
    run = runs / paper.run_name("mad_gnn")
    shutil.copytree(SHIPPED_RUN, run)  # a real run at its budget: update 625 of 625, one seed
    (shipped / "mad_gnn_n5" / "checkpoints" / "625").mkdir(parents=True)
    results.mkdir()
    park = lambda: paper.park(runs, ["mad_gnn"], parked, log=lambda _: None, shipped=shipped, results=results)  # noqa: E731
    for evaluated in (
        {"source": "run", "update": 5, "num_seeds": 1},  # an earlier update's
        {"source": "shipped", "update": 625, "num_seeds": 1},
    ):  # the shipped seed's, not the run's
        (results / "eval_mad_gnn.json").write_text(json.dumps(evaluated))
        assert park() == [parked / run.name]
        shutil.rmtree(parked)
    (results / "eval_mad_gnn.json").write_text(json.dumps({"source": "run", "update": 625, "num_seeds": 1}))
    assert park() == []
    shutil.rmtree(shipped / "mad_gnn_n5" / "checkpoints" / "625")  # not shipped: parked after all
    assert park() == [parked / run.name]


def test_a_run_at_the_last_update_its_budget_holds_is_finished(tmp_path):
    """1M env steps at 3,200 per update is 312 updates (998,400 steps): a run checkpointed at 312
    is finished, so the sweep does not resume it for nothing; at 311 it is not."""
    import json

    from experiments.paper import runs as paper

    run = tmp_path / paper.run_name("mad_gnn")
    (run / "checkpoints" / "311").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"num_envs": 128, "env": {"episode_length": 25}}))
    quiet = lambda _: None  # noqa: E731
    assert paper.unfinished(tmp_path, ["mad_gnn"], 1_000_000, shipped=None, log=quiet) == ["mad_gnn"]
    (run / "checkpoints" / "312").mkdir()
    assert paper.unfinished(tmp_path, ["mad_gnn"], 1_000_000, shipped=None, log=quiet) == []
    assert paper.unfinished(tmp_path, ["mad_gnn"], 2_000_000, shipped=None, log=quiet) == ["mad_gnn"]


def test_compare_reference_reports_each_reference_and_the_minutes_to_a_return(tmp_path):
    """``python -m experiments.paper.reference --variant mad_gnn --variant no_stability``: one
    reference row per variant (the mean over the original's seeds at each point), the run's mean
    over its seeds at the same points (±8k steps), and the wall minutes to first reach +150/+220."""
    import json

    from experiments.paper import reference as cr

    run = tmp_path / "run"
    run.mkdir()
    # 2 seeds, an update every 4k steps up to 208k; the seed mean rises by 1 per 1k steps from -50
    rows = [
        {
            "update": u,
            "seed": s,
            "env_steps": 4000 * u,
            "episode_return": 4.0 * u - 50 + (2 * s - 1),
            "wall_time": 60.0 * u,
        }
        for u in range(1, 53)
        for s in range(2)
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "cmp.json"
    cr.main(["--run", str(run), "--variant", "mad_gnn", "--variant", "no_stability", "--json", str(out)])
    got = json.loads(out.read_text())
    for v in ("mad_gnn", "no_stability"):
        want = np.mean([cr.at(s, r, 200_000) for s, r in cr.reference_curves(v).values()])
        assert got["references"][v]["200000"] == pytest.approx(want)
    assert got["variant"] == "mad_gnn" and got["reference"] == got["references"]["mad_gnn"]
    assert got["references"]["mad_gnn"]["100000"] != got["references"]["no_stability"]["100000"]
    r = got["runs"][run.name]  # by name: results never record a machine's absolute path
    assert r["at"]["100000"] == pytest.approx(50.0)  # updates 23..27 (92k..108k): mean return 4*25 - 50
    assert np.isnan(r["at"]["300000"]) and r["final_steps"] == 208_000
    assert r["minutes_to"] == {"150.0": 50.0, "220.0": None}  # 4u - 50 >= 150 first at u = 50, 60 s each


def test_compare_reference_draws_a_kept_paper_curve_beside_a_run(tmp_path):
    """``--run paper:<variant>`` reads that variant's compact curve (what a clone keeps of a paper
    run) and gives the same curve as the run it was compacted from; a variant it does not keep is
    refused by name."""
    import json

    from experiments.paper import curves as curves_io
    from experiments.paper import reference as cr

    run = tmp_path / "run"
    run.mkdir()
    rows = [
        {
            "update": u,
            "seed": s,
            "env_steps": 3200 * u,
            "episode_return": 2.0 * u + s,
            "goal_reach_rate": 0.5,
            "wall_time": 30.0 * u + s,
        }
        for u in range(1, 41)
        for s in range(3)
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    curves = tmp_path / "paper_curves.json"
    curves_io.write_curves({"no_stability": curves_io.compact_curve(rows, source="run")}, curves)
    steps, ret, wall = cr.run_curve("paper:no_stability", curves)
    want = cr.run_curve(run)
    np.testing.assert_array_equal(steps, want[0])
    np.testing.assert_allclose(ret, want[1], rtol=1e-4)  # the compact curve keeps 4 significant digits
    np.testing.assert_array_equal(wall, want[2])
    with pytest.raises(ValueError, match="not 'mad_gnn'"):
        cr.run_curve("paper:mad_gnn", curves)
    # the repository's own file keeps every paper variant at its full 2M budget
    for v in curves_io.VARIANTS:
        assert cr.run_curve(f"paper:{v}")[0][-1] == 2_000_000
