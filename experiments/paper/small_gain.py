"""How loose the magnitude's gain bound is, and which model errors the small-gain condition certifies.

``python -m experiments.paper.small_gain`` (``make small-gain``)

1. **The bound.** For fresh parameters and the shipped policies (navigation, and the grid's), the
   magnitude's l2 gain: the earlier bound (``ssm_gain_bound``, the LRU by ``max_k gamma_k / (1 -
   |lambda_k|)``), the library's bound (``Policy.magnitude_gain_bound``: the LRU's H-infinity norm
   bounded on a frequency grid, with the NN's first layer), and the gain gradient ascent finds
   (``estimate_magnitude_gain``, 4 restarts x 300 Adam steps over 30-step disturbances), on the
   first reset's graph of each system.
2. **The certificate.** Per model-error scenario, the plant's loop gain ``g`` from the policy's
   correction to ``w`` under the base controller (``mad_gnn.small_gain.loop_gain``), the residual that
   the base controller alone leaves in ``w`` (zero where the statement applies), and the largest
   magnitude gain it certifies, ``1 / (sqrt(m) g)``.

Writes ``small_gain.{json,md}`` to ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import pathlib

from experiments.common import RESULTS, machine, write_report
from mad_gnn.cli import prepare

RUNS = {
    "navigation": "experiments/checkpoints/mad_gnn_n5",
    "power_grid": "experiments/checkpoints/power_grid/power_grid_mad_gnn_n10_s3",
}
SCENARIOS = {
    "navigation": {
        "model mass x1.05": {"nominal_mass": 1.05},
        "model mass x1.2": {"nominal_mass": 1.2},
        "model mass x0.9": {"nominal_mass": 0.9},
        "model mass x0.5": {"nominal_mass": 0.5},
        "model damping x3": {"nominal_damping": 0.75},
        "model sensitivity x0.8": {"nominal_sensitivity": 4.0},
    },
    "power_grid": {
        "model inertia x0.9": {"nominal_inertia_scale": 0.9},
        "model inertia x0.7": {"nominal_inertia_scale": 0.7},
        "model inertia x1.3": {"nominal_inertia_scale": 1.3},
        "1 line trip": {"num_line_trips": 1},
    },
}
NUM_AGENTS = {"navigation": 5, "power_grid": 10}


def bound_rows(system_name: str, run: str) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from envs import registry
    from mad_gnn.evaluate import actor_config
    from mad_gnn.gnn import magnitude_gnn_gain_bound
    from mad_gnn.lru import ssm_gain_bound
    from mad_gnn.policy import estimate_magnitude_gain, make_policy
    from mad_gnn.run import load_run, params_of_seed

    config, state, _ = load_run(run)
    system = registry.get(config.system)
    spec = system.spec(config.env)
    policy = make_policy(actor_config(config), spec)
    obs, _ = system.reset(jax.random.PRNGKey(0), config.env, NUM_AGENTS[system_name])
    degree = jnp.max(obs.in_degree())
    rows = []
    for label, params in (
        ("fresh parameters", policy.init(jax.random.PRNGKey(0))),
        (f"shipped ({run.rsplit('/', 1)[-1]}, seed 0)", jax.tree.map(jnp.asarray, params_of_seed(state, 0))),
    ):
        mag = params["actor"]["magnitude"]
        cfg = policy.config
        earlier = ssm_gain_bound(mag["ssm"]) * magnitude_gnn_gain_bound(
            mag["gnn"], degree, cfg.mag_self_loops, cfg.mag_gnn_heads
        )
        bound = policy.magnitude_gain_bound(params, degree)
        found = jax.jit(lambda p, o, k: estimate_magnitude_gain(policy, p, o, k, horizon=30, steps=300, restarts=4))(
            params, obs, jax.random.PRNGKey(1)
        )
        rows.append(
            {
                "system": system_name,
                "parameters": label,
                "max_degree": int(degree),
                "earlier_bound": float(earlier),
                "bound": float(bound),
                "measured": float(found),
                "earlier_over_measured": float(earlier / found),
                "bound_over_measured": float(bound / found),
            }
        )
    return rows


def certificate_rows(system_name: str) -> list[dict]:
    import jax

    from envs import registry
    from mad_gnn import small_gain

    system = registry.get(system_name)
    base = system.default_params()
    m = system.spec(base).action_dim
    rows = []
    for label, change in SCENARIOS[system_name].items():
        params = base.replace(**change)
        report = jax.jit(lambda k, p=params: small_gain.loop_gain(system, p, k, NUM_AGENTS[system_name]))(
            jax.random.PRNGKey(0)
        )
        gain, residual = float(report["gain"]), float(report["residual"])
        applies = residual < 1e-4
        cert = small_gain.certificate(1.0, gain, m)
        rows.append(
            {
                "system": system_name,
                "scenario": label,
                "loop_gain": gain,
                "residual": residual,
                "applies": applies,
                "largest_gamma": cert["largest_gamma"] if applies else None,
            }
        )
    return rows


def markdown(doc: dict) -> str:
    out = [
        "# The magnitude's gain bound and the small-gain certificate",
        "",
        f"Machine: {doc['machine']['processor']} ({doc['machine']['cpu_count']} cores), jax {doc['machine']['jax']}, "
        f"{doc['date']}.",
        "",
        "## The bound against the measured gain",
        "",
        "| system | parameters | max degree | earlier bound | bound | measured | earlier / measured "
        "| bound / measured |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["bounds"]:
        out.append(
            f"| {r['system']} | {r['parameters']} | {r['max_degree']} | {r['earlier_bound']:.4g} | {r['bound']:.4g} | "
            f"{r['measured']:.4g} | {r['earlier_over_measured']:.0f}x | {r['bound_over_measured']:.0f}x |"
        )
    out += [
        "",
        "## The certificate: largest magnitude gain the small-gain condition certifies",
        "",
        "Loop gain g: v = u - u_base -> w through the plant under its base controller (linearised at the",
        "state it settles to). The condition sqrt(m) gamma g < 1 applies where the base controller alone",
        "takes the residual in w to zero.",
        "",
        "| system | scenario | loop gain g | residual under the base controller | largest certified gamma |",
        "|---|---|---|---|---|",
    ]
    for r in doc["certificates"]:
        largest = "does not apply (w is not in l2)" if not r["applies"] else f"{r['largest_gamma']:.3g}"
        out.append(f"| {r['system']} | {r['scenario']} | {r['loop_gain']:.4g} | {r['residual']:.2g} | {largest} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> None:
    prepare()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, default=RESULTS)
    args = ap.parse_args(argv)
    doc = {
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
        "bounds": [row for name, run in RUNS.items() for row in bound_rows(name, run)],
        "certificates": [row for name in SCENARIOS for row in certificate_rows(name)],
    }
    write_report(args.out, "small_gain", doc, markdown(doc))


if __name__ == "__main__":
    main()
