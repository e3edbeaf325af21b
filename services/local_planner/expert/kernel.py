"""The SFM expert's pedestrian term as a compiled loop (numba): one call instead of a Python
loop over the crowd, whose cost grew with every pedestrian. Same maths, term for term, as
``SFMExpert._pedestrians_reference`` (kept as the reference; tests hold the two within 1e-12).
Compiled at import and cached on disk (``cache=True``); ``error_model="numpy"`` makes a zero
distance give inf/NaN as the float maths does, which the expert then turns into a zero command.
"""

from __future__ import annotations

import math

from numba import njit

_SIGNATURE = ("UniTuple(float64, 3)(complex128, complex128, complex128, float64[:, ::1], float64, float64, "
              "float64, float64, float64, float64, float64, float64, float64, float64, float64, boolean, "
              "float64, float64)")


@njit(_SIGNATURE, cache=True, nogil=True, error_model="numpy")
def pedestrian_term(z, v, e_conj, pedestrians, tie, nid, cap, horizon, amp, behind, front, slope,
                    fov_cos, yield_time, yield_gap, step_fov, robot_radius, tiny):
    """(yield factor, repulsion x, repulsion y) of the pedestrians (rows x, y, radius, vx, vy)."""
    zt = z + tie
    first = math.inf
    total = 0j
    for i in range(pedestrians.shape[0]):
        q = complex(pedestrians[i, 0], pedestrians[i, 1])
        r = pedestrians[i, 2]
        u = v - complex(pedestrians[i, 3], pedestrians[i, 4])
        uc = u.conjugate()
        den = (u * uc).real
        if den < tiny:
            den = tiny
        rel = z - q
        t = -(rel * uc).real / den
        t = 0.0 if t < 0.0 else (yield_time if t > yield_time else t)
        if t < first and abs(rel + u * t) - r - robot_radius < yield_gap:
            first = t
        dz = zt - q
        if horizon > 0.0:
            t = (dz * uc).real / den
            if t < 0.0:
                dz = dz - u * (t if t > -horizon else -horizon)
        dist = abs(dz)
        exponent = (dist - (robot_radius + r)) * nid
        mag = math.exp(cap if cap < exponent else exponent)
        along = (dz * e_conj).real
        if step_fov:
            mag *= behind if along > fov_cos * dist else amp
        else:
            mag *= front - slope * (along / dist)
        total += dz * (mag / dist)
    factor = 1.0 if first == math.inf else first / yield_time
    return factor, total.real, total.imag
