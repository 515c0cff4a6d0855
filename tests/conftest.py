"""Shared test fixtures. Tests run on the CPU; the reference episodes are read in place."""
import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")
import mad_gnn  # noqa: E402,F401  (sets the XLA:CPU flag before any test starts JAX)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

FIXTURES = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures"
REFERENCE = FIXTURES / "navigation_reference.npz"


def load_reference():
    """The recorded episodes as a list of dicts of numpy arrays (float64)."""
    if not REFERENCE.exists():
        pytest.fail(f"reference episodes not found at {REFERENCE}; the checkout needs ../shared/ beside it")
    data = np.load(REFERENCE)
    return [{k.split("/", 1)[1]: data[k] for k in data.files if k.startswith(f"ep{e:02d}/")}
            for e in range(int(data["num_episodes"]))]


@pytest.fixture(scope="session")
def reference_episodes():
    return load_reference()
