"""Shared test fixtures. Tests run on the CPU; the reference episodes are read in place."""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite runs small programs once each, so compilation dominates: XLA:CPU's backend
# optimisation level 0 without LLVM's expensive passes compiles the PPO trainer in 22 s instead of
# 44 s (its tiny runs take 1.1 s instead of 0.6 s), and the older (non-MLIR) fusion emitters halve
# that again (tests/tiny.py's 2-update segment: 19 s -> 10 s; 2,073 fusions -> 1,547). Subprocesses
# started by tests inherit this. Numerics are those of any other XLA:CPU compilation, to float
# rounding; only the code is less optimised.
_TEST_FLAGS = (
    "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true --xla_cpu_use_fusion_emitters=false"
)
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _TEST_FLAGS).strip()
# Reruns load what an earlier run compiled: JAX's persistent compilation cache, keyed by the
# program, the flags and the jax version, kept outside the checkout (shared by the xdist workers
# and the subprocesses the tests start). A fresh machine compiles everything once.
# MAD_GNN_TEST_CACHE=0 turns it off; JAX_COMPILATION_CACHE_DIR picks another place. Off, it is off
# for the commands too: a command's or a script's ``main`` (``mad_gnn.cli.prepare()``, in the
# subprocesses the tests start) turns on the commands' own cache (~/.cache/mad_gnn/xla) unless
# MAD_GNN_CACHE=0, which would make a "cold" run load what an earlier one compiled. (Importing
# ``experiments`` sets nothing.)
if os.environ.get("MAD_GNN_TEST_CACHE", "1") != "0":
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(pathlib.Path.home() / ".cache" / "mad_gnn" / "xla-tests"))
else:
    os.environ["MAD_GNN_CACHE"] = "0"
from mad_gnn.xla import use_safe_cpu_scheduler  # noqa: E402

use_safe_cpu_scheduler()  # before any test starts JAX


def _pin_worker_to_its_cores():
    """Give each xdist worker its own share of the cores, before JAX starts. XLA:CPU sizes its
    thread pool by the cores a process may run on, so two free workers on two cores run four busy
    threads; pinned, the cold suite took 0.96x the wall time of free workers in two back-to-back
    pairs (docs/performance.md, "The test suite")."""
    worker, count = os.environ.get("PYTEST_XDIST_WORKER"), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if (
        not worker
        or count < 2
        or os.environ.get("MAD_GNN_TEST_PIN", "1") == "0"
        or not hasattr(os, "sched_setaffinity")
    ):
        return
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) >= count:
        os.environ["MAD_GNN_TEST_CORES"] = ",".join(map(str, cores))  # for a test that needs the machine's cores
        os.sched_setaffinity(0, cores[int(worker.removeprefix("gw")) % count :: count])


_pin_worker_to_its_cores()

import numpy as np  # noqa: E402
import pytest  # noqa: E402

FIXTURES = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures"
REFERENCE = FIXTURES / "navigation_reference.npz"


def load_reference():
    """The recorded episodes as a list of dicts of numpy arrays (float64)."""
    if not REFERENCE.exists():
        pytest.fail(f"reference episodes not found at {REFERENCE}; the checkout needs ../shared/ beside it")
    data = np.load(REFERENCE)
    return [
        {k.split("/", 1)[1]: data[k] for k in data.files if k.startswith(f"ep{e:02d}/")}
        for e in range(int(data["num_episodes"]))
    ]


@pytest.fixture(scope="module")
def reference_episodes():
    return load_reference()


# xdist (``--dist loadgroup --no-loadscope-reorder``, pyproject.toml) hands the groups of test files
# below (a file is a group of its own unless GROUPS names it) to the two workers in collection order
# as each frees up; a group's files run one after another in one worker. The files of a group share
# compiled programs through tests/tiny.py (the policies' initialisations), which a worker compiles
# once. Longest first keeps the workers' ends together (LPT scheduling): xdist's own reorder, by
# number of tests, put the 2-test, 70-s test_training last. The costs are summed test times of a
# cold run (seconds; 361 tests, an empty cache, nothing else running: 1,138 s over the two workers,
# 589 s of wall time); a file not listed goes after them, in the order pytest collects it.
COLD_SECONDS = {
    "test_ppo.py": 164,
    "test_policy.py": 121,
    "test_training.py": 96,
    "test_robustness.py": 83,
    "test_damaged_runs.py": 83,
    "test_stability.py": 79,
    "test_docs.py": 78,
    "test_networks.py": 50,
    "test_env.py": 49,
    "test_power_grid.py": 43,
    "test_sweep.py": 42,
    "test_power_grid_results.py": 41,
    "test_gnn.py": 31,
    "test_distributed.py": 28,
    "test_env_conformance.py": 24,
    "test_system_protocol.py": 24,
    "test_experiments_stability.py": 18,
    "test_paper_eval.py": 18,
    "test_shipped_checkpoints.py": 16,
    "test_lru.py": 14,
    "test_power_grid_monotone.py": 13,
    "test_xla.py": 11,
    "test_paper_report.py": 4,
    "test_flops.py": 3,
    "test_render.py": 2,
    "test_layout.py": 1,
    "test_docs_commands.py": 1,
    "test_commands.py": 60,
    "test_run_lock.py": 26,
    "test_navigation_wind.py": 12,
    "test_power_grid_steps.py": 10,
    "test_navigation_integral.py": 12,
    "test_washout.py": 15,
}
GROUPS = {"test_policy.py": "policies", "test_networks.py": "policies", "test_stability.py": "policies"}


def pytest_collection_modifyitems(items):
    group = {}
    for item in items:
        name = item.path.name
        group[name] = GROUPS.get(name, name)
        item.add_marker(pytest.mark.xdist_group(group[name]))
    cost = {}
    for name, g in group.items():
        cost[g] = cost.get(g, 0) + COLD_SECONDS.get(name, 0)
    # stable: a file's own order stays, and a group's files follow one another, the longest first
    items.sort(
        key=lambda item: (
            -cost[group[item.path.name]],
            group[item.path.name],
            -COLD_SECONDS.get(item.path.name, 0),
            item.path.name,
        )
    )
