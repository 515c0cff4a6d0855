"""The paper's report: curves over seeds, the ablation table beside the paper's numbers (no training)."""
import numpy as np

from experiments.evaluate import summarize_seeds
from experiments.paper_report import PAPER_TABLE1, curve, smooth, tables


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
    per_seed = [{5: {"episodes": 100, "return_mean": m, "return_std": 1.0, "goal_reach_rate": 0.5,
                     "collisions_per_agent": 0.1}} for m in (10.0, 20.0)]
    row = summarize_seeds(per_seed, 5)
    assert row["return_mean"] == 15.0 and row["return_std_seeds"] == 5.0 and row["return_per_agent"] == 3.0
    text = tables({"centralized_actor": {"rows": [row]}}, {})
    line = next(ln for ln in text.splitlines() if ln.startswith("| centralized actor |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[1] == "15.00 ± 5.00" and cells[2] == cells[3] == "N/A"
    assert cells[4] == f"{PAPER_TABLE1['centralized_actor'][5]:.3f}" and cells[5] == "N/A"
