"""Every built-in network system passes the protocol's conformance checks, and the boundary refuses
what does not (``envs.system``, ``mad_gnn.conformance``). The tutorial's system is checked by its
own page (tests/test_docs.py)."""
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
