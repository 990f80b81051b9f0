"""Cycle-to-cycle variability of stroke gait that is not locked to the heel-strike phase labels.

The label phase Φ crosses the integer k at heel strike k (the simulator's truth). The thigh
pattern is evaluated at a *kinematic* phase u(Φ) = Φ + d(Φ), where d is a C² cubic spline through
knots at every heel strike (d = 0), at the pattern's peak extension (k + τ_e, d = Δe_k) and at its
peak swing flexion (k + τ_f, d = Δf_k). So from cycle to cycle the peak extension and flexion
happen earlier or later in the cycle than the label phase says, with the stance fraction of that
cycle (Δe follows the toe-off) plus an independent timing drift. The amplitudes of peak extension
and peak flexion vary per cycle through a composite range scale

    S(Φ) = s(Φ) · (1 + x_e(Φ) w_e(u) + x_f(Φ) w_f(u))

with per-cycle processes x_e, x_f (smooth splines of AR(1) draws: a slow drift, not white
noise) and bumps w_e, w_f centred on the pattern's extension and flexion peaks.

Sizes from the published stroke figures, interpolated by a participant's severity between the
faster (severity 0) and the slow walkers (severity 1) of Öken et al. 2008 (Gait & Posture
27:506–511, 90 inpatients; within-session CV of single-support time 6.3 % vs 11.9 %, of peak
hip extension in stance 3.7 % vs 11.5 %, of knee flexion in swing 6.5 % vs 11.8 %, of step length
7.5 % vs 12.5 %). Temporal asymmetry from Patterson et al. 2008 (Arch Phys Med Rehabil
89:304–310): 55 % of 54 community-ambulating survivors asymmetric against the normative swing
ratio 0.9–1.1, more asymmetric the slower the walker.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from gaittools.simulate._profile import von_mises_bump, von_mises_bump_dtau

EXT_PEAK: float = 0.51
"""Phase of peak thigh extension of the embedded healthy profile (cycles after heel strike)."""
FLEX_PEAK: float = 0.88
"""Phase of peak swing flexion of the embedded healthy profile."""
NOMINAL_STANCE: float = 0.60
"""Stance fraction the embedded healthy profile belongs to."""
AMP_KAPPA: float = 4.0


def lerp(pair: tuple[float, float], severity: float) -> float:
    """Value between ``pair = (near-normal, severe)`` at ``severity`` in [0, 1]."""
    return float(pair[0] + (pair[1] - pair[0]) * severity)


def kinematic_phase(*, n_hs: int, ext_shift: np.ndarray, flex_shift: np.ndarray):
    """u(Φ) = Φ + d(Φ) for cycles 0..n_hs (arrays of length n_hs + 1); returns f(Φ) → (u, du/dΦ).

    d is 0 at every integer (heel strike) and Δe_j, Δf_j at j + EXT_PEAK, j + FLEX_PEAK; the shifts
    are clipped so that du/dΦ stays positive.
    """
    ext_shift = np.clip(np.asarray(ext_shift, float), -0.12, 0.12)
    flex_shift = np.clip(np.asarray(flex_shift, float), -0.08, 0.08)
    j = np.arange(-1, n_hs + 2)
    idx = np.clip(j, 0, n_hs)
    kp = np.concatenate([j, j + EXT_PEAK, j + FLEX_PEAK])
    kv = np.concatenate([np.zeros(j.size), ext_shift[idx], flex_shift[idx]])
    order = np.argsort(kp)
    spline = CubicSpline(kp[order], kv[order], bc_type="natural")
    ds = spline.derivative(1)
    lo, hi = float(kp.min()), float(kp.max())

    def f(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.clip(phi, lo, hi)
        d, dd = spline(p), ds(p)
        return phi + d, np.maximum(1.0 + dd, 0.05)

    return f


def amplitude_scale(*, scale, ext_process, flex_process):
    """Composite range scale S(u) = s(u) (1 + x_e(u) w_e(u) + x_f(u) w_f(u)) → f(u) → (S, dS/du).

    ``scale``, ``ext_process``, ``flex_process`` are per-cycle processes f(u) → (value, d/du) (range,
    relative extension and flexion amplitude changes), evaluated at the kinematic phase u (which
    stays in the same cycle as Φ: d = 0 at the heel strikes).
    """
    def f(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, dsv = scale(u)
        xe, dxe = ext_process(u)
        xf, dxf = flex_process(u)
        we = von_mises_bump(tau=u, center=EXT_PEAK, kappa=AMP_KAPPA)
        wf = von_mises_bump(tau=u, center=FLEX_PEAK, kappa=AMP_KAPPA)
        dwe = von_mises_bump_dtau(tau=u, center=EXT_PEAK, kappa=AMP_KAPPA)
        dwf = von_mises_bump_dtau(tau=u, center=FLEX_PEAK, kappa=AMP_KAPPA)
        m = 1.0 + xe * we + xf * wf
        dm = dxe * we + xe * dwe + dxf * wf + xf * dwf
        return s * m, dsv * m + s * dm

    return f
