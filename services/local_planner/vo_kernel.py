"""``vo``'s first-contact times as one compiled loop (numba): per candidate velocity, the earliest
contact with any disc, without the (candidates x discs) temporaries of the numpy form, whose cost
grew faster than the crowd once they outgrew the cache. The maths is
:func:`services.local_planner.vo.disc_collision_times` followed by ``min(axis=1)``, operation for
operation (kept as the reference; tests hold the two equal bit for bit). Compiled at import and
cached on disk (``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_SIGNATURE = "float64[::1](float64, float64, float64[:, ::1], float64[:, ::1], float64[::1])"


@njit(_SIGNATURE, cache=True, nogil=True, error_model="numpy")
def first_contact_times(x, y, candidates, discs, reach):
    """(S,): for each candidate velocity (S, 2) of a disc at (x, y), the first time it touches one
    of the discs (N, >=5: x, y, radius, vx, vy, each moving at its velocity), its own radius plus the
    disc's ``reach[n] + radius``; 0 when already overlapping and not separating, inf when none (a
    disc with a NaN coordinate never touches, as in the numpy form, where every test on it is false)."""
    count = candidates.shape[0]
    out = np.full(count, np.inf)
    for n in range(discs.shape[0]):
        ox, oy = x - discs[n, 0], y - discs[n, 1]
        total = reach[n] + discs[n, 2]
        c = (ox * ox + oy * oy) - total * total
        for s in range(count):
            rx, ry = candidates[s, 0] - discs[n, 3], candidates[s, 1] - discs[n, 4]
            a = rx * rx + ry * ry
            b = ox * rx + oy * ry
            if c <= 0.0:
                time = 0.0 if b < 0.0 else math.inf
            else:
                disc = b * b - a * c
                if disc >= 0.0 and b < 0.0 and a > 1e-12:
                    root = (-b - math.sqrt(max(disc, 0.0))) / a
                    time = max(root, 0.0)
                else:
                    time = math.inf
            if time < out[s]:
                out[s] = time
    return out


_TRACK_SIGNATURE = "float64[::1](float64, float64, float64[:, ::1], float64[:, :, ::1], float64, float64[::1])"


@njit(_TRACK_SIGNATURE, cache=True, nogil=True, error_model="numpy")
def track_contact_times(x, y, candidates, tracks, period, reach):
    """(S,): :func:`services.local_planner.vo_privileged.track_contact_times_numpy` as one loop, operation
    for operation: per candidate and person, the segments of the person's track in order until the
    first contact (a contact in one segment comes before any in the next), and none past the
    candidate's earliest contact so far."""
    count, people, segments = candidates.shape[0], tracks.shape[1], tracks.shape[0] - 1
    out = np.full(count, np.inf)
    for s in range(count):
        vx, vy = candidates[s, 0], candidates[s, 1]
        for n in range(people):
            for k in range(segments):
                start = k * period
                if start >= out[s]:
                    break
                px, py = tracks[k, n, 0], tracks[k, n, 1]
                ux, uy = (tracks[k + 1, n, 0] - px) / period, (tracks[k + 1, n, 1] - py) / period
                ox, oy = (x + vx * start) - px, (y + vy * start) - py
                rx, ry = vx - ux, vy - uy
                a = rx * rx + ry * ry
                b = ox * rx + oy * ry
                c = (ox * ox + oy * oy) - reach[n] * reach[n]
                if c <= 0.0:
                    time = 0.0 if b < 0.0 else math.inf
                else:
                    disc = b * b - a * c
                    time = math.inf
                    if disc >= 0.0 and b < 0.0 and a > 1e-12:
                        root = (-b - math.sqrt(max(disc, 0.0))) / a
                        if root <= period:
                            time = max(root, 0.0)
                if time < math.inf:
                    if start + time < out[s]:
                        out[s] = start + time
                    break
    return out
