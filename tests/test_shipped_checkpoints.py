"""The trained policies under ``experiments/checkpoints/`` load and act on a fresh clone."""

import hashlib
import json
import pathlib
import shutil

import numpy as np
import pytest

from mad_gnn import checkpoint as ckpt
from mad_gnn.config import TrainConfig
from mad_gnn.evaluate import evaluate
from mad_gnn.run import load_run, train_run

SHIPPED = sorted(
    p
    for p in (pathlib.Path(__file__).parents[1] / "experiments" / "checkpoints").iterdir()
    if (p / "config.json").exists()
)


def test_there_is_a_shipped_policy_and_each_folder_is_named_for_its_variant():
    """The folders ``experiments.paper.resolve`` falls back to: ``<variant>_n<N>``."""
    assert [p.name for p in SHIPPED] == ["centralized_actor_n5", "mad_gnn_n5", "mlp_critic_n5", "no_stability_n5"]
    for p in SHIPPED:
        config = ckpt.read_config(p)
        assert p.name == f"{config.variant}_n{config.num_agents}" and config.num_seeds == 1


@pytest.mark.parametrize("run_dir", SHIPPED, ids=lambda p: p.name)
def test_shipped_checkpoint_round_trips_and_acts(run_dir):
    config = ckpt.read_config(run_dir)
    assert TrainConfig.from_dict(json.loads(config.to_json())) == config
    assert TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text())) == config
    _, state, step = load_run(run_dir)
    assert 0 < step <= config.num_updates  # an interim policy stops short of its run's budget (README)
    per_seed = evaluate(config, state.params, [config.num_agents], episodes=2, stacked=True)
    for r in per_seed:
        assert np.isfinite(r[config.num_agents]["return_mean"])


@pytest.mark.parametrize("run_dir", SHIPPED, ids=lambda p: p.name)
def test_a_mismatched_config_is_refused_and_nothing_is_overwritten(run_dir, tmp_path):
    copy = tmp_path / run_dir.name
    shutil.copytree(run_dir, copy)
    digest = lambda d: {
        str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob("*")) if p.is_file()
    }
    before = digest(copy)
    config = ckpt.read_config(copy).replace(lr=1e-2)
    with pytest.raises(ckpt.CheckpointError, match="lr: checkpoint"):
        train_run(config, copy, resume=True, progress=False, log=lambda _: None)
    with pytest.raises(ckpt.CheckpointError, match="already holds checkpoints"):
        train_run(ckpt.read_config(copy), copy, resume=False, progress=False, log=lambda _: None)
    assert digest(copy) == before
