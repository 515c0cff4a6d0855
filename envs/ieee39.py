"""The IEEE 39-bus New England system, Kron-reduced to its 10 generators (classical machine model).

Constants for ``envs.power_grid`` (``instance="ieee39"``), shipped as numbers so that the runtime
needs nothing beyond JAX. ``derive()`` recomputes them from the sources (``python -m envs.ieee39``
prints them; it needs PYPOWER, ``pip install pypower``).

Sources.
  * Network, loads and generator dispatch: PYPOWER's ``case39`` (MATPOWER's, from G. W. Bills et
    al., "On-line stability analysis study", EEI RP90-1, 1970, via M. A. Pai, "Energy Function
    Analysis for Power System Stability", Kluwer 1989, and T. Athay, R. Podmore, S. Virmani, "A
    practical method for the direct analysis of transient stability", IEEE Trans. PAS-98(2), 1979).
    Its AC power flow is solved with PYPOWER (``runpf``).
  * Inertia constants H (s) and transient reactances x'_d (pu), on the 100 MVA system base: Athay
    et al. (1979) as tabulated in I. Hiskens, "IEEE PES Task Force on Benchmark Systems for
    Stability Controls: IEEE 10-generator, 39-bus system" (2013). ANDES's ``ieee39_full.xlsx``
    (GENROU) lists the same values on a 1000 MVA base (its M = 2H is 1/5 of H here, its xd1 10x
    x'_d here). The source gives no damping (D = 0); ``envs.power_grid`` adds its own.
  * Bus positions (only for a communication radius): ANDES's ``ieee39.xlsx`` bus coordinates
    (longitude/latitude) of each generator's high-voltage neighbour (bus 39, which has none there,
    at the midpoint of its neighbours 1 and 9), projected to km and given in units of 100 km.

Reduction. Loads become constant admittances ``(P_d - j Q_d) / |V|^2`` at the solved voltages; each
generator is a constant EMF ``E_i = V_i + j x'_d,i I_i`` behind its transient reactance (``I_i`` its
solved current); eliminating every network bus (Kron reduction) leaves ``Y_red = G + jB`` between
the 10 internal nodes. The electrical power is ``P_e,i = sum_j |E_i||E_j| (G_ij cos d_ij + B_ij
sin d_ij)``; keeping the transfer conductances at their equilibrium values (the usual "lossless
reduced network" of direct stability methods, e.g. Pai 1989) leaves the swing-equation coupling
``b_ij = |E_i||E_j| B_ij`` (``B_RED``) and the effective power ``P_i = sum_j b_ij sin(d*_i - d*_j)``
(``P_EFF``: the mechanical power less the conductance terms at the equilibrium), so the
equilibrium ``DELTA_STAR`` is exact and sum_i P_i = 0. The reduced network is dense: every pair of
generators is coupled (b_ij in [0.29, 5.0] pu).

Generator order: the buses of ``GEN_BUS`` (PYPOWER's order).
"""

from __future__ import annotations

import numpy as np

GEN_BUS = (30, 31, 32, 33, 34, 35, 36, 37, 38, 39)
BASE_MVA = 100.0
FREQUENCY_HZ = 60.0
# Athay et al. (1979), 100 MVA base, in GEN_BUS order (bus 39 is the rest of the interconnection).
H = (42.0, 30.3, 35.8, 28.6, 26.0, 34.8, 26.4, 24.3, 34.5, 500.0)  # s
XD_PRIME = (0.031, 0.0697, 0.0531, 0.0436, 0.132, 0.05, 0.049, 0.057, 0.057, 0.006)  # pu
# Each generator's high-voltage neighbour (its step-up transformer's other end), for positions.
HV_BUS = (2, 6, 10, 19, 20, 22, 23, 25, 29, (1, 9))

# ---- derived by derive() (python -m envs.ieee39) -----------------------------------------------
# BEGIN DERIVED
# reduced network's power at the equilibrium vs the power flow's dispatch: max error 3.9e-13 pu
B_RED = (
    (
        0.0,
        1.03741796279,
        1.24916780803,
        1.14896194268,
        0.490242942293,
        1.16425715238,
        0.947593467165,
        3.16020581875,
        1.71080824208,
        5.02015306518,
    ),
    (
        1.03741796279,
        0.0,
        2.20862682545,
        0.686058586537,
        0.290950810593,
        0.695540261758,
        0.56605795244,
        0.556323980608,
        0.449458723465,
        3.02286962023,
    ),
    (
        1.24916780803,
        2.20862682545,
        0.0,
        0.92852464584,
        0.395812983853,
        0.940958474848,
        0.765840361399,
        0.675512175741,
        0.569156302091,
        3.03000845624,
    ),
    (
        1.14896194268,
        0.686058586537,
        0.92852464584,
        0.0,
        2.63933245361,
        1.88952865866,
        1.53807055889,
        0.679808234203,
        0.773094860558,
        1.41268377118,
    ),
    (
        0.490242942293,
        0.290950810593,
        0.395812983853,
        2.63933245361,
        0.0,
        0.813916831283,
        0.662441876053,
        0.289692973262,
        0.326366763373,
        0.598702628516,
    ),
    (
        1.16425715238,
        0.695540261758,
        0.940958474848,
        1.88952865866,
        0.813916831283,
        0.0,
        4.05238967887,
        0.688930484679,
        0.784072538294,
        1.43228675073,
    ),
    (
        0.947593467165,
        0.56605795244,
        0.765840361399,
        1.53807055889,
        0.662441876053,
        4.05238967887,
        0.0,
        0.56071387026,
        0.638071189541,
        1.1656409635,
    ),
    (
        3.16020581875,
        0.556323980608,
        0.675512175741,
        0.679808234203,
        0.289692973262,
        0.688930484679,
        0.56071387026,
        0.0,
        1.32332903706,
        2.50653577715,
    ),
    (
        1.71080824208,
        0.449458723465,
        0.569156302091,
        0.773094860558,
        0.326366763373,
        0.784072538294,
        0.638071189541,
        1.32332903706,
        0.0,
        1.50623575906,
    ),
    (
        5.02015306518,
        3.02286962023,
        3.03000845624,
        1.41268377118,
        0.598702628516,
        1.43228675073,
        1.1656409635,
        2.50653577715,
        1.50623575906,
        0.0,
    ),
)
DELTA_STAR = (
    -0.0614913039272,
    0.399599122223,
    0.306479394926,
    0.255245161175,
    0.46565597707,
    0.294119589594,
    0.306409749053,
    0.256253590166,
    0.485604484731,
    -0.19744158689,
)
E_MAG = (
    1.10014198893,
    1.23669907242,
    1.15053451598,
    1.08047994145,
    1.39672543924,
    1.19075224819,
    1.13933999699,
    1.06954807054,
    1.13623922087,
    1.03620959349,
)
P_EFF = (
    -3.45849305206,
    2.61264819976,
    1.63606700086,
    -0.0510510697114,
    1.54605227329,
    0.758094170764,
    0.788656322708,
    1.55794973338,
    2.72749779582,
    -8.11742137482,
)
POSITIONS = (
    (
        -0.657645995316,
        0.540327783523,
    ),
    (
        -0.813638833837,
        -0.818484227617,
    ),
    (
        -0.61197321547,
        -0.897594970128,
    ),
    (
        0.440621007194,
        -0.44873774559,
    ),
    (
        0.626415829573,
        -0.518612637493,
    ),
    (
        0.678913950959,
        -0.261070732044,
    ),
    (
        1.1354825217,
        -0.458807558147,
    ),
    (
        -0.714831846744,
        0.833993584791,
    ),
    (
        1.56017337314,
        2.11056694013,
    ),
    (
        -1.6435167912,
        -0.0815804374288,
    ),
)
# END DERIVED


def inertia() -> np.ndarray:
    """``M_i = 2 H_i / omega_s`` (pu s^2 / rad on 100 MVA): the swing equation in rad and rad/s."""
    return 2.0 * np.asarray(H) / (2.0 * np.pi * FREQUENCY_HZ)


def derive() -> dict:
    """The reduced model from PYPOWER's ``case39`` and the machine table above (needs pypower)."""
    from pypower.api import case39, ext2int, makeYbus, ppoption, runpf
    from pypower.idx_bus import PD, QD, VA, VM
    from pypower.idx_gen import GEN_BUS as GB
    from pypower.idx_gen import PG, QG

    solved, ok = runpf(case39(), ppoption(VERBOSE=0, OUT_ALL=0))
    if not ok:
        raise RuntimeError("case39's power flow did not converge")
    ppc = ext2int(solved)
    base, bus, gen, branch = ppc["baseMVA"], ppc["bus"], ppc["gen"], ppc["branch"]
    ybus = np.asarray(makeYbus(base, bus, branch)[0].todense())
    v = bus[:, VM] * np.exp(1j * np.deg2rad(bus[:, VA]))
    gbus = gen[:, GB].astype(int)
    if tuple(int(b) for b in solved["gen"][:, GB]) != GEN_BUS:
        raise RuntimeError(f"case39's generators are not at {GEN_BUS}")
    xd = np.asarray(XD_PRIME)
    s_gen = (gen[:, PG] + 1j * gen[:, QG]) / base
    emf = v[gbus] + 1j * xd * np.conj(s_gen / v[gbus])
    # Network buses with loads as admittances, plus each generator's internal node behind x'_d.
    y_nn = ybus + np.diag((bus[:, PD] - 1j * bus[:, QD]) / base / np.abs(v) ** 2)
    y_g = 1.0 / (1j * xd)
    y_nn[gbus, gbus] += y_g
    y_ng = np.zeros((len(bus), len(gbus)), complex)
    y_ng[gbus, np.arange(len(gbus))] = -y_g
    y_red = np.diag(y_g) - y_ng.T @ np.linalg.solve(y_nn, y_ng)
    e, delta = np.abs(emf), np.angle(emf)
    b = e[:, None] * e[None, :] * y_red.imag
    np.fill_diagonal(b, 0.0)
    b = 0.5 * (b + b.T)  # symmetric to rounding already; exactly so
    p_eff = (b * np.sin(delta[:, None] - delta[None, :])).sum(axis=1)
    # The same power from the full (lossy) reduced network at the equilibrium: a check of the reduction.
    p_elec = np.real(emf * np.conj(y_red @ emf))
    return {"B_RED": b, "DELTA_STAR": delta, "E_MAG": e, "P_EFF": p_eff, "P_GEN": s_gen.real, "P_ELEC": p_elec}


def _positions_from_andes() -> np.ndarray:
    """Generator positions (100 km) from ANDES's bus coordinates (needs andes and pandas)."""
    import importlib.resources

    import pandas as pd

    path = importlib.resources.files("andes") / "cases" / "ieee39" / "ieee39.xlsx"
    buses = pd.read_excel(path, sheet_name="Bus").set_index("idx")
    lon_lat = []
    for hv in HV_BUS:
        hv = hv if isinstance(hv, tuple) else (hv,)
        lon_lat.append(np.mean([[buses.loc[b, "xcoord"], buses.loc[b, "ycoord"]] for b in hv], axis=0))
    lon_lat = np.asarray(lon_lat, float)
    lat0 = np.deg2rad(lon_lat[:, 1].mean())
    km = 6371.0 * np.deg2rad(lon_lat - lon_lat.mean(axis=0)) * np.array([np.cos(lat0), 1.0])
    return km / 100.0


def _num(v) -> str:
    s = f"{float(v):.12g}"
    return (s if any(c in s for c in ".en") else s + ".0") + ","


def _source(name: str, x) -> str:
    """``x`` as a Python tuple literal (12 significant digits, lines under 110 characters)."""

    def row(values, indent):
        items, lines, line = [_num(v) for v in values], [], ""
        for it in items:
            if len(indent) + len(line) + len(it) + 1 > 108:
                lines.append(line.rstrip())
                line = ""
            line += it + " "
        lines.append(line.rstrip())
        return f"\n{indent}".join(lines)

    x = np.asarray(x, float)
    if x.ndim == 1:
        return f"{name} = (\n    {row(x, '    ')}\n)\n"
    rows = "\n".join(f"    ({row(r, '     ')})," for r in x)
    return f"{name} = (\n{rows}\n)\n"


if __name__ == "__main__":
    d = derive()
    print(
        f"# reduced network's power at the equilibrium vs the power flow's dispatch: "
        f"max error {np.abs(d['P_ELEC'] - d['P_GEN']).max():.1e} pu"
    )
    for name in ("B_RED", "DELTA_STAR", "E_MAG", "P_EFF"):
        print(_source(name, d[name]), end="")
    try:
        print(_source("POSITIONS", _positions_from_andes()), end="")
    except ImportError:
        print("# POSITIONS need andes (pip install andes)")
