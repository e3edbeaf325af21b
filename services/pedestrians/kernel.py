"""The crowd's per-tick force and integration as one compiled loop (numba), for small crowds.

:meth:`PedestrianCrowd.step` in numpy makes some forty array calls per tick, and with ten
pedestrians their fixed cost is most of the time. This kernel does the same maths (the numpy
path in ``services.pedestrians.core`` stays the reference, and tests hold the two within 1e-12
over whole episodes) in one call: the driving term, the pair repulsion of
:func:`shared.sfm.repulsion` (collision prediction and field of view included), the walls of
:class:`shared.sfm.WallTerms`, then the semi-implicit Euler step with the speed cap. It is
compiled when this module is first imported and cached on disk (``cache=True``), so services
start without a compile pause. The results are not bit-identical to numpy's (sums and ``exp``
round differently in the last bit), but they are deterministic: the same inputs give the same
states.

Arguments are packed into few arrays because a compiled call's fixed cost grows with their number.
"""

from __future__ import annotations

import math

from numba import njit

from shared.sfm import TINY

AGENT_SPEED, AGENT_MAX_SPEED, AGENT_ACTIVE, AGENT_TOLERANCE = range(4)
"""Rows of the (4, M) per-agent array: desired speed, speed cap, 1/0 walking, target tolerance."""
PAIR_RSUM, PAIR_NEG_INV_DECAY, PAIR_AMPLITUDE, PAIR_BEHIND, PAIR_FOV_SLOPE = range(5)
"""Planes of the (5, M, K) pair array: the :class:`shared.sfm.PairTerms` fields of those names."""
(SCALAR_INV_TAU, SCALAR_DT, SCALAR_HORIZON, SCALAR_MAX_EXPONENT, SCALAR_COS_HALF, SCALAR_CLIP,
 SCALAR_STEP_FOV, SCALAR_ANISOTROPIC) = range(8)
"""Entries of the scalar array (flags as 0.0 / 1.0)."""
SCALARS = 8

_SIGNATURE = ("boolean(complex128[::1], complex128[::1], complex128[::1], float64[:, ::1], "
              "complex128[::1], complex128[::1], complex128[:, ::1], float64[:, :, ::1], float64[::1], "
              "float64[:, ::1], float64[::1], float64[:, ::1], float64[:, ::1], complex128[::1], boolean)")


@njit(_SIGNATURE, cache=True, nogil=True)
def crowd_step(z, v, targets, agent, centres, other_vel, tie, pair, scalars, walls, robot,
               obstacles, states, force, check_targets):
    """Advance the M agents at ``z``/``v`` (complex, updated in place) by one tick.

    With ``check_targets``, returns False, changing nothing, when some walking agent is within
    its tolerance of its target (the caller moves targets on once and calls again without the
    check, as the numpy path does); True after the step, with ``states``
    (M, 5: x, y, radius, vx, vy) filled. centres, other_vel: the K discs [agents, robot?,
    obstacles]; the first M are ``z``/``v`` themselves, the robot's (if ``robot`` has 6 entries)
    and the obstacles' centres (rows x, y, ...) are copied in here. walls: (3, 4) rows gain x,
    gain y, offset of each wall's exponent, then (2, 4) push x, push y (rows 3, 4).
    """
    m, k = tie.shape
    if check_targets:
        for a in range(m):
            if abs(targets[a] - z[a]) < agent[AGENT_TOLERANCE, a]:
                return False
    inv_tau, dt, horizon = scalars[SCALAR_INV_TAU], scalars[SCALAR_DT], scalars[SCALAR_HORIZON]
    max_exponent, cos_half = scalars[SCALAR_MAX_EXPONENT], scalars[SCALAR_COS_HALF]
    clip, step_fov = scalars[SCALAR_CLIP] > 0.0, scalars[SCALAR_STEP_FOV] > 0.0
    anisotropic = scalars[SCALAR_ANISOTROPIC] > 0.0
    first_obstacle = k - obstacles.shape[0]
    if robot.shape[0] == 6:
        centres[m] = complex(robot[0], robot[1])
        other_vel[m] = complex(robot[3], robot[4])
    for i in range(obstacles.shape[0]):
        centres[first_obstacle + i] = complex(obstacles[i, 0], obstacles[i, 1])
    for a in range(m):
        delta = targets[a] - z[a]
        e = delta * (agent[AGENT_ACTIVE, a] / max(abs(delta), 1e-12))
        total = (agent[AGENT_SPEED, a] * e - v[a]) * inv_tau
        va, za = v[a], z[a]
        repulsion = 0j
        for b in range(k):
            dz = (za + tie[a, b]) - centres[b]
            if horizon > 0.0:
                u = va - other_vel[b]
                speed_sq = abs(u)
                speed_sq *= speed_sq
                t = (dz * u.conjugate()).real / max(speed_sq, TINY)
                t = min(max(t, -horizon), 0.0)
                dz -= u * t
            d = abs(dz)
            mag = (d - pair[PAIR_RSUM, a, b]) * pair[PAIR_NEG_INV_DECAY, a, b]
            if clip:
                mag = min(mag, max_exponent)
            mag = math.exp(mag)
            if anisotropic:
                along = (dz * e.conjugate()).real
                if step_fov:
                    mag *= pair[PAIR_BEHIND, a, b] if along > -cos_half * d else pair[PAIR_AMPLITUDE, a, b]
                else:
                    slope = pair[PAIR_FOV_SLOPE, a, b]
                    mag *= (pair[PAIR_AMPLITUDE, a, b] - slope) - slope * (along / d)
            else:
                mag *= pair[PAIR_AMPLITUDE, a, b]
            repulsion += dz * (mag / d)
        wall_x = wall_y = 0.0
        for j in range(walls.shape[1]):
            w = math.exp(min(za.real * walls[0, j] + za.imag * walls[1, j] + walls[2, j], max_exponent))
            wall_x += w * walls[3, j]
            wall_y += w * walls[4, j]
        force[a] = (total + repulsion + complex(wall_x, wall_y)) * dt
    for a in range(m):
        va = v[a] + force[a]
        va *= min(1.0, agent[AGENT_MAX_SPEED, a] / max(abs(va), 1e-12))
        v[a] = va
        z[a] += va * dt
        states[a, 0], states[a, 1], states[a, 3], states[a, 4] = z[a].real, z[a].imag, va.real, va.imag
    return True
