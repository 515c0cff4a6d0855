"""The XLA settings the commands apply (mad_gnn.xla), checked in fresh processes: they act before JAX starts."""
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

PROBE = ("import experiments, jax; c = jax.config; "
         "print(c.jax_enable_compilation_cache, c.jax_compilation_cache_dir)")


def probe(code=PROBE, **env):
    base = {k: v for k, v in os.environ.items() if k not in ("MAD_GNN_CACHE", "JAX_COMPILATION_CACHE_DIR",
                                                             "JAX_ENABLE_COMPILATION_CACHE")}
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env={**base, **env}, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout.split()


@pytest.mark.parametrize("inherited", [None, "/tmp/somewhere"])
def test_mad_gnn_cache_0_turns_the_cache_off_even_with_an_inherited_directory(inherited):
    """A parent that imported ``experiments`` passes its cache directory on in the environment; a child
    started with ``MAD_GNN_CACHE=0`` (a benchmark's cold start) must not use it."""
    env = {"MAD_GNN_CACHE": "0"} | ({"JAX_COMPILATION_CACHE_DIR": inherited} if inherited else {})
    enabled, _ = probe(**env)
    assert enabled == "False"


def test_the_commands_cache_is_on_by_default_where_the_variable_points(tmp_path):
    enabled, where = probe(JAX_COMPILATION_CACHE_DIR=str(tmp_path))
    assert enabled == "True" and where == str(tmp_path)
    enabled, where = probe(HOME=str(tmp_path))
    assert enabled == "True" and where == str(tmp_path / ".cache" / "mad_gnn" / "xla")


def test_importing_a_benchmark_keeps_the_cache_and_its_main_turns_it_off(tmp_path):
    """The benchmarks compile cold, but only when run: a process that imports their functions (the
    suite collects test_flops in every worker) keeps the cache on, and so keys its programs as the
    commands it shares the cache with do (whether the cache is on is part of the key)."""
    code = ("import experiments, jax; import experiments.benchmarks.flops; a = jax.config.jax_enable_compilation_cache; "
            "from experiments.benchmarks import compile_cold; compile_cold(); "
            "print(a, jax.config.jax_enable_compilation_cache)")
    assert probe(code, JAX_COMPILATION_CACHE_DIR=str(tmp_path)) == ["True", "False"]


# The scheduler flag set on importing mad_gnn, and the guard of the entry points (mad_gnn.xla), in
# fresh processes started without it: the suite's other XLA flags are kept, the flag and the opt-out go.
FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def without_the_flag(**env) -> dict:
    base = {k: v for k, v in os.environ.items() if k != "MAD_GNN_KEEP_XLA_FLAGS"}
    base["XLA_FLAGS"] = " ".join(f for f in base.get("XLA_FLAGS", "").split() if not f.startswith(FLAG))
    return {**base, **env}


def run_fresh(code: str, timeout: float = 300, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=without_the_flag(**env), capture_output=True,
                          text=True, timeout=timeout)


SMALL = ("from mad_gnn.policy import PolicyConfig, make_policy\n"
         "from envs import registry\n"
         "system = registry.get('navigation')\n"
         "env = system.params_class(max_agents=2, num_obstacles=0)\n"
         "config = PolicyConfig(gnn_attention_layers=1, msg_hidden_layers=0, mag_gnn_features=(16,), actor_mlp=(32,), "
         "critic_mlp=(32,))\n")


def test_importing_mad_gnn_sets_the_flag_and_a_vmapped_program_of_the_library_finishes():
    code = ("import os, mad_gnn\n" + SMALL +
            "import jax\n"
            "from mad_gnn.conformance import any_parameters\n"
            "from mad_gnn.rollout import rollout\n"
            "policy = make_policy(config, system.spec(env))\n"
            "params = any_parameters(policy, jax.random.PRNGKey(0))\n"
            "ret = jax.jit(jax.vmap(lambda k: rollout(system, env, policy, params, k, 2, length=10)[0].team_reward.sum()))\n"
            "print(ret(jax.random.split(jax.random.PRNGKey(1), 8)).shape)\n"
            "print(os.environ['XLA_FLAGS'])\n")
    res = run_fresh(code)
    assert res.returncode == 0, res.stderr[-3000:]
    shape, flags = res.stdout.strip().splitlines()[-2:]
    assert shape == "(8,)" and FLAG + "=false" in flags.split()
    assert "--xla_backend_optimization_level=0" in flags.split()  # the other flags are kept


def test_a_backend_started_without_the_flag_is_refused_at_once_naming_the_fix():
    code = ("import jax\nprint(jax.numpy.ones(3).sum())\n" + SMALL +
            "try:\n    make_policy(config, system.spec(env))\n"
            "except RuntimeError as e:\n    print(e)\nelse:\n    print('built')\n")
    res = run_fresh(code, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    message = res.stdout.strip().splitlines()[-1]
    assert message.startswith("mad_gnn.policy.make_policy: JAX's CPU backend started without "
                              f"{FLAG}=false in XLA_FLAGS"), message
    for fix in ("hangs", "Import mad_gnn (or call mad_gnn.xla.use_safe_cpu_scheduler()) before JAX's first computation",
                f"XLA_FLAGS={FLAG}=false", "MAD_GNN_KEEP_XLA_FLAGS=1"):
        assert fix in message, (fix, message)


def test_mad_gnn_keep_xla_flags_leaves_xla_flags_alone_and_turns_the_check_off():
    code = ("import os, jax\nprint(jax.numpy.ones(3).sum())\nimport mad_gnn\nprint(os.environ['XLA_FLAGS'])\n" + SMALL +
            "make_policy(config, system.spec(env))\nprint('built')\n")
    env = without_the_flag()
    res = run_fresh(code, timeout=120, MAD_GNN_KEEP_XLA_FLAGS="1")
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-2:] == [env["XLA_FLAGS"], "built"]
    res = run_fresh("import os, mad_gnn; print(os.environ.get('XLA_FLAGS', ''))", timeout=120,
                    MAD_GNN_KEEP_XLA_FLAGS="1")
    assert res.returncode == 0 and res.stdout.strip() == env["XLA_FLAGS"], res.stderr[-3000:]
