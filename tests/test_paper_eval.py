"""``experiments.paper.evaluate`` on a fresh clone: it evaluates the shipped checkpoint, and never
replaces the evaluation of all the seeds of a paper run (Table 1's mean over training seeds) by
the evaluation of the one seed that was shipped."""

import json

from experiments.paper import evaluate as paper_eval
from experiments.paper import runs as paper


def test_a_shipped_checkpoints_evaluation_goes_beside_the_runs_evaluation_of_all_its_seeds(tmp_path):
    shipped = paper.SHIPPED / "mad_gnn_n5"
    run_eval = {
        "run": "/root/runs/paper_mad_gnn_n5_s5",
        "source": "run",
        "variant": "mad_gnn",
        "num_seeds": 5,
        "update": 625,
        "rows": [{"N": 5, "return_mean": 360.15, "per_seed_return": [361.8] * 5}],
    }
    (tmp_path / "eval_mad_gnn.json").write_text(json.dumps(run_eval))
    args = ["--runs", str(shipped), "--sizes", "5", "--episodes", "2", "--chunk", "2", "--out", str(tmp_path)]
    assert paper_eval.main(args) == 0
    assert json.loads((tmp_path / "eval_mad_gnn.json").read_text()) == run_eval  # kept as it was
    got = json.loads((tmp_path / "eval_mad_gnn_shipped.json").read_text())
    assert (got["source"], got["num_seeds"], got["update"], [r["N"] for r in got["rows"]]) == ("shipped", 1, 625, [5])
    assert got["rows"][0]["episodes"] == 2 and abs(got["rows"][0]["return_mean"]) < 1e4

    # where the file holds no more seeds than the new evaluation, it is replaced as before
    (tmp_path / "eval_mad_gnn.json").write_text(json.dumps({**run_eval, "num_seeds": 1}))
    assert paper_eval.target(tmp_path, got) == tmp_path / "eval_mad_gnn.json"
    assert paper_eval.target(tmp_path, {**got, "variant": "no_stability"}) == tmp_path / "eval_no_stability.json"
    # a run that is not the paper run (a probe of ours) never replaces the paper run's evaluation
    probe = {**run_eval, "run": "/root/runs/p_maginit7_n5_s5"}
    assert paper_eval.target(tmp_path, probe) == tmp_path / "eval_p_maginit7_n5_s5.json"
    assert paper_eval.target(tmp_path, run_eval) == tmp_path / "eval_mad_gnn.json"
