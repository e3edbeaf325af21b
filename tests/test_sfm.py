"""Social Force Model core: the published behaviour of each term (Helbing & Molnar 1995)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import sfm
from shared.sfm import DEFAULT_PARAMS, SFMParams

P = DEFAULT_PARAMS
ROOM = np.array([-4.0, 4.0, -1.0, 14.0])


def _one(x: float, y: float) -> np.ndarray:
    return np.array([[x, y]], dtype=float)


def _norm(v: np.ndarray) -> float:
    return float(np.hypot(v[..., 0], v[..., 1]).squeeze())


def test_agent_repulsion_points_away_from_other():
    pos = _one(0.0, 0.0)
    for other in ([1.0, 0.0], [0.0, -0.8], [-0.5, 0.7]):
        f = sfm.agent_repulsion(pos, np.array([0.3]), np.zeros((1, 2)), np.array([other]),
                                np.array([0.3]))[0]
        away = -np.array(other) / np.hypot(*other)
        assert f @ away == pytest.approx(np.hypot(*f), rel=1e-9)
        assert np.hypot(*f) > 0.0


def test_agent_repulsion_decays_exponentially_with_distance():
    """|f| = A exp((r_ab - d)/B): the ratio at two distances is exp(delta_d / B)."""
    r = np.array([0.3])
    mags = []
    for d in (0.8, 1.1, 1.7):
        f = sfm.agent_repulsion(_one(0, 0), r, np.array([[1.0, 0.0]]), _one(d, 0), r)[0]
        mags.append(_norm(f))
    assert mags[0] / mags[1] == pytest.approx(math.exp(0.3 / P.agent_range), rel=1e-6)
    assert mags[1] / mags[2] == pytest.approx(math.exp(0.6 / P.agent_range), rel=1e-6)
    assert mags[0] == pytest.approx(P.agent_strength * math.exp((0.6 - 0.8) / P.agent_range), rel=1e-6)


def test_agent_behind_feels_less_than_agent_in_front():
    """HM1995 field of view: outside +/-100 deg of the direction of motion the weight is c = 0.5."""
    r = np.array([0.3])
    heading = np.array([[0.0, 1.0]])
    front = _norm(sfm.agent_repulsion(_one(0, 0), r, heading, _one(0, 1.0), r))
    behind = _norm(sfm.agent_repulsion(_one(0, 0), r, heading, _one(0, -1.0), r))
    side = _norm(sfm.agent_repulsion(_one(0, 0), r, heading, _one(1.0, 0), r))
    assert behind == pytest.approx(P.fov_outside_weight * front, rel=1e-6)
    assert side == pytest.approx(front, rel=1e-6)
    assert behind < front


def test_smooth_field_of_view_form():
    lam = 0.3
    params = SFMParams(fov_lambda=lam)
    r = np.array([0.3])
    heading = np.array([[1.0, 0.0]])
    front = _norm(sfm.agent_repulsion(_one(0, 0), r, heading, _one(1.0, 0), r, params))
    behind = _norm(sfm.agent_repulsion(_one(0, 0), r, heading, _one(-1.0, 0), r, params))
    side = _norm(sfm.agent_repulsion(_one(0, 0), r, heading, _one(0, 1.0), r, params))
    assert behind / front == pytest.approx(lam, rel=1e-6)
    assert side / front == pytest.approx((1 + lam) / 2, rel=1e-6)
    w = sfm.fov_weight(np.array([1.0, 0.0]), np.array([-1.0, 0.0]), params)
    assert float(w) == pytest.approx(lam)


def test_fov_weight_step():
    e = np.array([1.0, 0.0])
    inside = np.array([math.cos(math.radians(99)), math.sin(math.radians(99))])
    outside = np.array([math.cos(math.radians(101)), math.sin(math.radians(101))])
    assert float(sfm.fov_weight(e, inside)) == 1.0
    assert float(sfm.fov_weight(e, outside)) == P.fov_outside_weight
    assert float(sfm.fov_weight(np.zeros(2), outside)) == 1.0


def test_relaxation_to_desired_speed_with_time_constant_tau():
    """A lone agent from rest: v(t) = v0 (1 - exp(-t/tau)); after tau it is ~63 % of the way."""
    v0, dt = 1.2, 0.001
    pos, vel = _one(0, 0), np.zeros((1, 2))
    goal = np.array([[100.0, 0.0]])
    for _ in range(round(P.tau / dt)):
        vel = vel + sfm.desired_force(pos, vel, goal, v0) * dt
        pos = pos + vel * dt
    assert _norm(vel) / v0 == pytest.approx(1 - math.exp(-1), abs=0.005)
    for _ in range(round(4 * P.tau / dt)):
        vel = vel + sfm.desired_force(pos, vel, goal, v0) * dt
    assert _norm(vel) == pytest.approx(v0 * (1 - math.exp(-5)), abs=0.01)
    assert vel[0, 1] == 0.0


def test_desired_force_on_goal_is_finite_and_brakes():
    vel = np.array([[0.4, -0.2]])
    f = sfm.desired_force(_one(2.0, 3.0), vel, np.array([[2.0, 3.0]]), 1.3)
    assert np.all(np.isfinite(f))
    np.testing.assert_allclose(f, -vel / P.tau)


def test_coincident_agents_repel_deterministically_without_nan():
    """Two agents on the same point push apart along x (the higher index towards +x)."""
    pos = np.array([[1.0, 1.0], [1.0, 1.0]])
    r = np.full(2, 0.3)
    e = np.array([[0.0, 1.0], [0.0, 0.0]])
    f = sfm.agent_repulsion(pos, r, e, pos, r, skip_self=True)
    assert np.all(np.isfinite(f))
    assert f[0, 0] < -1.0 and f[1, 0] > 1.0
    np.testing.assert_allclose(f[:, 1], 0.0, atol=1e-9)
    f2 = sfm.agent_repulsion(pos, r, e, pos, r, skip_self=True)
    assert f.tobytes() == f2.tobytes()
    three = np.array([[1.0, 1.0]] * 3)
    assert np.all(np.isfinite(sfm.agent_repulsion(three, np.full(3, 0.3), np.zeros((3, 2)), three,
                                                  np.full(3, 0.3), skip_self=True)))


def test_total_force_finite_when_everything_coincides():
    pos = np.array([[0.0, 0.0], [0.0, 0.0]])
    vel = np.zeros((2, 2))
    others = np.array([[0.0, 0.0, 0.3, 0.0, 0.0], [0.0, 0.0, 0.3, 0.0, 0.0]])
    obstacles = np.array([[0.0, 0.0, 0.5, 0.0, 0.0]])
    room = np.array([0.0, 0.0 + 1e-9, 0.0, 1e-9])
    f = sfm.total_force(pos, vel, np.full(2, 0.3), pos.copy(), 1.2, others=others,
                        others_include_self=True, obstacles=obstacles, room=room,
                        params=SFMParams(prediction_horizon=2.0))
    assert np.all(np.isfinite(f))


def test_obstacle_repulsion_points_away_and_uses_gap_to_disc_edge():
    """HM1995 border potential: g is the distance from the agent's centre to the disc edge."""
    obstacle = np.array([[0.0, 5.0, 0.4, 0.0, 0.0]])
    f = sfm.obstacle_repulsion(_one(0.0, 4.0), obstacle)[0]
    assert f[1] < 0.0 and abs(f[0]) < 1e-6
    gap = 1.0 - 0.4
    assert _norm(f) == pytest.approx(P.obstacle_strength / P.obstacle_range * math.exp(-gap / P.obstacle_range),
                                     rel=1e-6)
    bigger = sfm.obstacle_repulsion(_one(0.0, 4.0), np.array([[0.0, 5.0, 0.5, 0.0, 0.0]]))[0]
    assert _norm(bigger) / _norm(f) == pytest.approx(math.exp(0.1 / P.obstacle_range), rel=1e-6)
    diag = sfm.obstacle_repulsion(_one(1.0, 6.0), obstacle)[0]
    assert diag[0] > 0.0 and diag[1] > 0.0 and diag[0] == pytest.approx(diag[1])


@pytest.mark.parametrize("point, direction", [
    ((-3.5, 6.0), (1.0, 0.0)),
    ((3.5, 6.0), (-1.0, 0.0)),
    ((0.0, -0.5), (0.0, 1.0)),
    ((0.0, 13.5), (0.0, -1.0)),
])
def test_wall_repulsion_points_into_the_room(point, direction):
    f = sfm.wall_repulsion(_one(*point), ROOM)[0]
    unit = f / np.hypot(*f)
    np.testing.assert_allclose(unit, direction, atol=1e-6)
    gap = 0.5
    assert _norm(f) == pytest.approx(P.wall_strength / P.wall_range * math.exp(-gap / P.wall_range), rel=1e-4)


def test_wall_repulsion_vectorised_and_absent_for_infinite_room():
    pos = np.array([[-3.5, 6.0], [3.5, 6.0], [0.0, 6.0]])
    f = sfm.wall_repulsion(pos, ROOM)
    assert f[0, 0] > 0 > f[1, 0]
    assert abs(f[2, 0]) < 1e-3
    none = sfm.wall_repulsion(pos, np.array([-np.inf, np.inf, -np.inf, np.inf]))
    assert np.all(none == 0.0)


def test_total_force_is_the_sum_of_its_terms():
    pos = np.array([[0.0, 0.0], [1.0, 0.5]])
    vel = np.array([[0.2, 0.1], [-0.3, 0.0]])
    r = np.array([0.3, 0.25])
    goal = np.array([[3.0, 3.0], [-2.0, 0.5]])
    speed = np.array([1.2, 1.0])
    others = np.concatenate((pos, r[:, None], vel), axis=1)
    obstacles = np.array([[0.5, 2.0, 0.4, 0.0, 0.0]])
    room = np.array([-2.0, 2.0, -1.0, 4.0])
    total = sfm.total_force(pos, vel, r, goal, speed, others=others, others_include_self=True,
                            obstacles=obstacles, room=room)
    e, _ = sfm.unit_towards(pos, goal)
    expect = (sfm.desired_force(pos, vel, goal, speed)
              + sfm.agent_repulsion(pos, r, e, pos, r, skip_self=True, vel=vel, other_vel=vel)
              + sfm.obstacle_repulsion(pos, obstacles)
              + sfm.wall_repulsion(pos, room))
    np.testing.assert_allclose(total, expect, rtol=1e-12, atol=1e-12)


def test_collision_prediction_reacts_to_an_approaching_agent():
    """Zanlungo et al. 2011: an agent heading at me counts where it will be, one leaving less."""
    params = SFMParams(prediction_horizon=2.0)
    plain = SFMParams(prediction_horizon=0.0)
    r = np.array([0.3])
    here, still = _one(0, 0), np.zeros((1, 2))
    other = _one(3.0, 0.2)
    approaching = sfm.agent_repulsion(here, r, np.zeros((1, 2)), other, r, params,
                                      vel=still, other_vel=_one(-1.0, 0.0))
    leaving = sfm.agent_repulsion(here, r, np.zeros((1, 2)), other, r, params,
                                  vel=still, other_vel=_one(1.0, 0.0))
    static = sfm.agent_repulsion(here, r, np.zeros((1, 2)), other, r)
    unpredicted = sfm.agent_repulsion(here, r, np.zeros((1, 2)), other, r, plain,
                                      vel=still, other_vel=_one(-1.0, 0.0))
    np.testing.assert_allclose(unpredicted, static)
    assert _norm(approaching) > 10 * _norm(static)
    assert _norm(leaving) == pytest.approx(_norm(static))
    assert approaching[0, 1] < 0.0


def test_cap_speed():
    vel = np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    capped = sfm.cap_speed(vel, np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(capped, [[0.6, 0.8], [0.3, 0.4], [0.0, 0.0]])
    assert np.all(np.isfinite(sfm.cap_speed(vel, 0.0)))


def test_params_validation():
    with pytest.raises(ValueError, match="tau"):
        SFMParams(tau=0.0)
    with pytest.raises(ValueError, match="fov_lambda"):
        SFMParams(fov_lambda=1.5)


def test_determinism_bit_identical():
    rng = np.random.default_rng(3)
    pos = rng.uniform(-3, 3, (12, 2))
    vel = rng.uniform(-1, 1, (12, 2))
    r = np.full(12, 0.3)
    others = np.concatenate((pos, r[:, None], vel), axis=1)
    args = dict(others=others, others_include_self=True, obstacles=np.array([[0.0, 0.0, 0.5]]),
                room=ROOM)
    a = sfm.total_force(pos, vel, r, pos[::-1].copy(), 1.2, **args)
    b = sfm.total_force(pos.copy(), vel.copy(), r.copy(), pos[::-1].copy(), 1.2, **args)
    assert a.tobytes() == b.tobytes()


coord = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(coord, coord), min_size=1, max_size=6), st.booleans())
def test_never_nan_or_inf(points, duplicate):
    pos = np.array(points, dtype=float)
    if duplicate:
        pos = np.concatenate((pos, pos[:1]))
    n = len(pos)
    vel = np.zeros((n, 2))
    r = np.full(n, 0.3)
    others = np.concatenate((pos, r[:, None], vel), axis=1)
    obstacles = np.concatenate((pos[:1], [[0.4, 0.0, 0.0]]), axis=1)
    for params in (P, SFMParams(fov_lambda=0.2, prediction_horizon=2.0)):
        f = sfm.total_force(pos, vel, r, pos[::-1].copy(), 1.2, params, others=others,
                            others_include_self=True, obstacles=obstacles, room=ROOM)
        assert np.all(np.isfinite(f))
