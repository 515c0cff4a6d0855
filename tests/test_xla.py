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
