"""Every built-in network system passes the protocol's conformance checks, and the boundary refuses
what does not (``envs.system``, ``mad_gnn.conformance``). The tutorial's system is checked by its
own page (tests/test_docs.py)."""

import pathlib

import jax
import pytest

from envs import registry
from envs.system import NetworkSystem
from mad_gnn.config import TrainConfig
from mad_gnn.conformance import check_conformance
from mad_gnn.ppo import make_trainer

SYSTEMS = {
    "navigation": dict(max_agents=4, num_obstacles=2, episode_length=6),
    "power_grid": dict(max_agents=5, episode_length=6, substeps=4),
}


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_builtin_system_conforms(name):
    system = registry.get(name)
    check_conformance(system, system.default_params(**SYSTEMS[name]), sizes=(1, 3, 4))


def test_unknown_system_is_refused_by_name():
    with pytest.raises(ValueError, match="TrainConfig.system: unknown system 'nope'"):
        TrainConfig(system="nope")


def test_a_system_that_does_not_implement_the_protocol_is_refused():
    class Half(NetworkSystem):
        name, params_class = "half", dict

        def reset(self, key, params, num_agents):
            return None

    with pytest.raises(TypeError, match="does not implement NetworkSystem.spec"):
        make_trainer(TrainConfig(), system=Half())

    class Duck:
        def reset(self, key, params, num_agents):
            return None

    registry.register("duck", Duck)
    try:
        with pytest.raises(TypeError, match=r"missing \['spec', 'step'"):
            registry.get("duck")
    finally:
        registry._REGISTERED.pop("duck")


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_team_larger_than_the_padding_is_refused(name):
    system = registry.get(name)
    params = system.default_params(**SYSTEMS[name])
    with pytest.raises(ValueError, match="num_agents"):
        system.reset(jax.random.PRNGKey(0), params, params.max_agents + 1)
    with pytest.raises(ValueError, match="TrainConfig.num_agents"):
        TrainConfig(system=name, env=params, num_agents=params.max_agents + 1)


def test_config_names_the_system_of_a_bad_env_field():
    with pytest.raises(ValueError, match=r"env.num_obstacles.*power_grid"):
        TrainConfig().replace(system="power_grid", **{"env.num_obstacles": 2})
    config = TrainConfig().replace(system="power_grid", **{"env.max_agents": 12})
    assert config.env.max_agents == 12 and type(config.env).__name__ == "PowerGridParams"
    again = TrainConfig.from_dict(config.to_dict())
    assert again == config  # a saved run of either system reads back as it was


def test_a_system_is_named_by_module_file_or_installed_entry_point(tmp_path, monkeypatch):
    """``module:CLASS`` on the path, ``path/to/file.py:CLASS`` anywhere, and an entry point of the
    group ``mad_gnn.systems`` of an installed distribution (a real ``*.dist-info`` on the path, as
    pip writes it) all name the tutorial's ring; a file is recorded with its absolute path."""
    ring = pathlib.Path(__file__).resolve().parents[1] / "docs" / "examples" / "ring.py"
    (tmp_path / "ring_example_mod.py").write_text(ring.read_text())
    info = tmp_path / "ring_example_pkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ring-example-pkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[mad_gnn.systems]\nring_example = ring_example_mod:Ring\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "ring_example" in registry.names()
    for name in ("ring_example", "ring_example_mod:Ring", f"{ring}:Ring"):
        system = registry.get(name)
        assert system.name == "ring" and system.spec(system.default_params()).action_dim == 1
    monkeypatch.chdir(ring.parent)
    assert registry.canonical("ring.py:Ring") == f"{ring}:Ring"
    from mad_gnn.config import TrainConfig

    config = TrainConfig(system="ring_example_mod:Ring", num_agents=3)
    assert TrainConfig.from_dict(config.to_dict()) == config  # what config.json holds loads again


def test_a_system_that_cannot_be_loaded_is_named(tmp_path):
    bad = tmp_path / "broken_system.py"
    bad.write_text("raise RuntimeError('boom')\n")
    with pytest.raises(ValueError, match=r"cannot import file .*broken_system.py.*RuntimeError: boom"):
        registry.get(f"{bad}:Thing")
    with pytest.raises(ValueError, match=r"cannot import module 'no_such_module_anywhere'"):
        registry.get("no_such_module_anywhere:Thing")
    with pytest.raises(ValueError, match=r"has no attribute 'Nope'"):
        registry.get("envs.navigation:Nope")
    with pytest.raises(ValueError, match="unknown system 'nowhere'.*module:CLASS"):
        registry.get("nowhere")
