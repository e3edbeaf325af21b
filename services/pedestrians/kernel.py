"""The crowd's per-tick force and integration as one compiled loop (numba).

:meth:`PedestrianCrowd.step` in numpy makes some forty array calls per tick, and with ten
pedestrians their fixed cost is most of the time. This kernel does the same maths (the numpy
path in ``services.pedestrians.core`` stays the reference, and tests hold the two within 1e-12
over whole episodes) in one call: the driving term, the pair repulsion of
:func:`shared.sfm.repulsion` (collision prediction and field of view included), the walls of
:class:`shared.sfm.WallTerms`, then the semi-implicit Euler step with the speed cap. A pedestrian
feels at most ``scalars[SCALAR_NEIGHBOURS]`` other pedestrians, the nearest (found on a cell grid
by :func:`nearest_others`, so a tick grows with the crowd, not with its square), and always the
robot and every obstacle; with no more pedestrians than that, every pair counts. It is
compiled when this module is first imported and cached on disk (``cache=True``), so services
start without a compile pause. The results are not bit-identical to numpy's (sums and ``exp``
round differently in the last bit), but they are deterministic: the same inputs give the same
states.

Arguments are packed into few arrays because a compiled call's fixed cost grows with their number.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from shared.sfm import TIE, TINY

AGENT_SPEED, AGENT_MAX_SPEED, AGENT_ACTIVE, AGENT_TOLERANCE = range(4)
"""Rows of the (4, M) per-agent array: desired speed, speed cap, 1/0 walking, target tolerance."""
PAIR_RSUM, PAIR_NEG_INV_DECAY, PAIR_AMPLITUDE, PAIR_BEHIND, PAIR_FOV_SLOPE = range(5)
"""Last axis of the (M, K, 5) pair array: the :class:`shared.sfm.PairTerms` fields of those names
(a pair's five side by side, so a row's few robot and obstacle columns share cache lines)."""
(SCALAR_INV_TAU, SCALAR_DT, SCALAR_HORIZON, SCALAR_MAX_EXPONENT, SCALAR_COS_HALF, SCALAR_CLIP,
 SCALAR_STEP_FOV, SCALAR_ANISOTROPIC, SCALAR_NEIGHBOURS) = range(9)
"""Entries of the scalar array (flags as 0.0 / 1.0; SCALAR_NEIGHBOURS 0 for every pair)."""
SCALARS = 9
POINTS_PER_CELL = 4.0
"""The grid's cells hold about this many pedestrians each (the cell side follows the crowd's spread)."""


@njit(cache=True, nogil=True)
def _offer(a, za, first, last, order, zs, best_d, best_i, found):
    """Offer the points in grid slots [first, last) to ``a``'s ``count``-nearest list (sorted by
    distance, then index); returns how many the list holds."""
    count = best_d.shape[0]
    for slot in range(first, last):
        b = order[slot]
        if b == a:
            continue
        d = zs[slot] - za
        d2 = d.real * d.real + d.imag * d.imag
        k = found
        if found == count:
            if d2 > best_d[count - 1] or (d2 == best_d[count - 1] and b > best_i[count - 1]):
                continue
            k = count - 1
        else:
            found += 1
        while k > 0 and (best_d[k - 1] > d2 or (best_d[k - 1] == d2 and best_i[k - 1] > b)):
            best_d[k], best_i[k] = best_d[k - 1], best_i[k - 1]
            k -= 1
        best_d[k], best_i[k] = d2, b
    return found


@njit("void(complex128[::1], int64, int64[:, ::1])", cache=True, nogil=True)
def nearest_others(z, count, out):
    """``out[a]``: the indices of the ``count`` points of ``z`` nearest ``z[a]`` (centre distance,
    ties to the lower index; ``a`` itself left out), in ascending order of index. Needs
    ``count < len(z)``.

    The points go into a uniform grid (counting sort by cell, row by row, so a row of cells is one
    run of slots); each point's cells are searched ring by ring until every cell not yet searched
    (inside the grid) lies farther than the ``count``-th nearest found, so the result is exactly
    that of sorting every distance.
    """
    m = z.shape[0]
    x_min = x_max = z[0].real
    y_min = y_max = z[0].imag
    for a in range(1, m):
        x_min, x_max = min(x_min, z[a].real), max(x_max, z[a].real)
        y_min, y_max = min(y_min, z[a].imag), max(y_max, z[a].imag)
    width, height = max(x_max - x_min, 1e-9), max(y_max - y_min, 1e-9)
    side = math.sqrt(POINTS_PER_CELL * width * height / m)
    nx, ny = int(width / side) + 1, int(height / side) + 1
    while nx * ny > 4 * m + 4:
        side *= 2.0
        nx, ny = int(width / side) + 1, int(height / side) + 1
    cell_x, cell_y = np.empty(m, np.int64), np.empty(m, np.int64)
    first = np.zeros(nx * ny + 1, np.int64)
    for a in range(m):
        cell_x[a] = min(int((z[a].real - x_min) / side), nx - 1)
        cell_y[a] = min(int((z[a].imag - y_min) / side), ny - 1)
        first[cell_y[a] * nx + cell_x[a] + 1] += 1
    for c in range(nx * ny):
        first[c + 1] += first[c]
    fill = first[:-1].copy()
    order = np.empty(m, np.int64)
    zs = np.empty(m, np.complex128)
    for a in range(m):
        c = cell_y[a] * nx + cell_x[a]
        order[fill[c]], zs[fill[c]] = a, z[a]
        fill[c] += 1
    best_d, best_i = np.empty(count), np.empty(count, np.int64)
    for a in range(m):
        found, ring, ix, iy, za = 0, 0, cell_x[a], cell_y[a], z[a]
        while True:
            low_x, high_x = max(ix - ring, 0), min(ix + ring, nx - 1)
            for jy in range(max(iy - ring, 0), min(iy + ring, ny - 1) + 1):
                row = jy * nx
                if jy == iy - ring or jy == iy + ring:
                    found = _offer(a, za, first[row + low_x], first[row + high_x + 1], order, zs, best_d, best_i, found)
                    continue
                if ix - ring >= 0:
                    found = _offer(a, za, first[row + ix - ring], first[row + ix - ring + 1], order, zs,
                                   best_d, best_i, found)
                if ix + ring < nx:
                    found = _offer(a, za, first[row + ix + ring], first[row + ix + ring + 1], order, zs,
                                   best_d, best_i, found)
            px, py = za.real - x_min, za.imag - y_min
            reach = min(px - (ix - ring) * side if ix > ring else math.inf,
                        (ix + ring + 1) * side - px if ix + ring < nx - 1 else math.inf,
                        py - (iy - ring) * side if iy > ring else math.inf,
                        (iy + ring + 1) * side - py if iy + ring < ny - 1 else math.inf)
            if reach == math.inf or (found == count and reach * reach > best_d[count - 1]):
                break
            ring += 1
        for k in range(count):
            b, j = best_i[k], k
            while j > 0 and out[a, j - 1] > b:
                out[a, j] = out[a, j - 1]
                j -= 1
            out[a, j] = b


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
    gain y, offset of each wall's exponent, then (2, 4) push x, push y (rows 3, 4). The radius
    column of ``states`` (set by the caller) gives two pedestrians' radius sum when the cap holds.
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
    neighbours = int(scalars[SCALAR_NEIGHBOURS])
    capped = 0 < neighbours < m - 1
    near = np.empty((m if capped else 0, neighbours if capped else 0), np.int64)
    pp_amplitude = pp_behind = pp_slope = pp_neg_inv_decay = 0.0
    if capped:
        nearest_others(z, neighbours, near)
        # Every pair of two pedestrians has the same constants (the radius sum aside), so the capped
        # loop takes them from one such pair, not from the (M, K) planes: no cache misses per pair.
        pp_amplitude, pp_behind = pair[0, 1, PAIR_AMPLITUDE], pair[0, 1, PAIR_BEHIND]
        pp_slope, pp_neg_inv_decay = pair[0, 1, PAIR_FOV_SLOPE], pair[0, 1, PAIR_NEG_INV_DECAY]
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
        for slot in range(neighbours + k - m if capped else k):
            if capped and slot < neighbours:
                b = near[a, slot]
                tie_ab = complex(TIE if a > b else -TIE, 0.0)
                rsum, amplitude, behind, slope = states[a, 2] + states[b, 2], pp_amplitude, pp_behind, pp_slope
                neg_inv_decay = pp_neg_inv_decay
            else:
                b = slot + m - neighbours if capped else slot
                tie_ab = complex(-TIE, 0.0) if capped else tie[a, b]  # capped: b is the robot or an obstacle
                rsum, neg_inv_decay = pair[a, b, PAIR_RSUM], pair[a, b, PAIR_NEG_INV_DECAY]
                amplitude, behind = pair[a, b, PAIR_AMPLITUDE], pair[a, b, PAIR_BEHIND]
                slope = pair[a, b, PAIR_FOV_SLOPE]
            dz = (za + tie_ab) - centres[b]
            if horizon > 0.0:
                u = va - other_vel[b]
                speed_sq = abs(u)
                speed_sq *= speed_sq
                t = (dz * u.conjugate()).real / max(speed_sq, TINY)
                t = min(max(t, -horizon), 0.0)
                dz -= u * t
            d = abs(dz)
            mag = (d - rsum) * neg_inv_decay
            if clip:
                mag = min(mag, max_exponent)
            mag = math.exp(mag)
            if anisotropic:
                along = (dz * e.conjugate()).real
                if step_fov:
                    mag *= behind if along > -cos_half * d else amplitude
                else:
                    mag *= (amplitude - slope) - slope * (along / d)
            else:
                mag *= amplitude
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
