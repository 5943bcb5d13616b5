"""TCP's controller laws, Beta decoding, the two mixing rules and the route planner,
against hand-computed numbers. Ego frame: x forward, y left; CARLA steer positive right."""

from __future__ import annotations

import math

import numpy as np
import pytest

from efficientfuser.config import ControlConfig
from efficientfuser.control.mixing import (
    Controls,
    TurningStatus,
    beta_points,
    decode_beta_action,
    finalize,
    mix_dynamic,
    mix_tcp,
    prefer_from_losses,
)
from efficientfuser.control.pid import (
    PIDController,
    WaypointTracker,
    aim_point,
    desired_speed,
    heading_angle,
)
from efficientfuser.control.planner import RoutePlanner, gps_to_local

STRAIGHT = np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]])
# default turn PID on a fresh window of 40 zeros: e * (0.75 + 0.75 / 40 + 0.3)
TURN_GAIN_FIRST_STEP = 0.75 + 0.75 / 40 + 0.3


# --- PID --------------------------------------------------------------------------------------


def test_pid_integral_is_window_mean_and_derivative_last_difference():
    pid = PIDController(1.0, 1.0, 1.0, n=4)  # window starts [0, 0, 0, 0]
    assert pid.step(2.0) == pytest.approx(2.0 + 0.5 + 2.0)  # window [0,0,0,2]: mean .5, diff 2
    assert pid.step(2.0) == pytest.approx(2.0 + 1.0 + 0.0)  # window [0,0,2,2]: mean 1, diff 0
    assert pid.step(-2.0) == pytest.approx(-2.0 + 0.5 - 4.0)  # window [0,2,2,-2]
    pid.reset()
    assert pid.step(2.0) == pytest.approx(4.5)


def test_desired_speed_is_mean_segment_over_dt_not_from_origin():
    wp = np.array([[1.0, 0.0], [2.0, 0.0], [4.0, 0.0], [7.0, 0.0]])  # segments 1, 2, 3
    assert desired_speed(wp, 0.5) == pytest.approx(4.0)  # mean 2 m / 0.5 s
    assert desired_speed(np.array([[0, 0], [3, 4.0]]), 0.5) == pytest.approx(10.0)


def test_aim_point_and_angles():
    # midpoint norms 3, 5, 7: 3 and 5 tie at distance 1 from 4 m, the earlier pair wins
    assert aim_point(STRAIGHT, 4.0).tolist() == [2.0, 0.0]
    assert aim_point(STRAIGHT, 6.5).tolist() == [6.0, 0.0]  # midpoint norm 7
    assert heading_angle((5.0, 0.0)) == pytest.approx(0.0)
    assert heading_angle((1.0, -1.0)) == pytest.approx(0.5)  # 45 deg right
    assert heading_angle((1.0, 1.0)) == pytest.approx(-0.5)  # 45 deg left
    assert heading_angle((0.0, -3.0)) == pytest.approx(1.0)  # 90 deg right


def test_straight_ahead_with_hand_gains():
    cfg = ControlConfig(speed_kp=1.0, speed_ki=0.5, speed_kd=0.2, speed_window=4)
    throttle, steer, brake, meta = WaypointTracker(cfg).step(STRAIGHT, 3.0, (20.0, 0.0))
    assert meta["desired_speed"] == pytest.approx(4.0)
    assert steer == 0.0 and brake == 0.0 and not meta["use_target"]
    # delta = clip(4 - 3, 0, 0.25) = 0.25; window [0,0,0,.25]: 0.25 + 0.5 * 0.0625 + 0.2 * 0.25
    assert meta["delta"] == pytest.approx(0.25)
    assert throttle == pytest.approx(0.33125)


def test_default_gains_clip_throttle():
    throttle, _, brake, _ = WaypointTracker(ControlConfig()).step(STRAIGHT, 3.0, (20.0, 0.0))
    # 5 * .25 + .5 * .25 / 40 + 1 * .25 = 1.503 -> max_throttle
    assert throttle == pytest.approx(0.75) and brake == 0.0


def test_left_turn_gives_negative_steer():
    wp = np.array([[2.0, 0.5], [4.0, 1.5], [6.0, 3.0], [8.0, 5.0]])
    throttle, steer, brake, meta = WaypointTracker(ControlConfig()).step(wp, 3.0, (20.0, 10.0))
    angle = math.degrees(math.atan2(-0.5, 2.0)) / 90  # aim (2, .5): -0.15596
    assert meta["aim"] == (2.0, 0.5) and not meta["use_target"]
    assert meta["angle_final"] == pytest.approx(angle)
    assert steer == pytest.approx(TURN_GAIN_FIRST_STEP * angle) and steer < 0
    right = WaypointTracker(ControlConfig()).step(wp * [1, -1], 3.0, (20.0, -10.0))[1]
    assert right == pytest.approx(-steer)


def test_target_point_takes_over_when_it_disagrees_and_is_near():
    tracker = WaypointTracker(ControlConfig())
    # target 45 deg left, 5 m ahead: |angle_target - angle_last| = .5 > .3 and 5 < 10 m
    _, steer, _, meta = tracker.step(STRAIGHT, 3.0, (5.0, 5.0))
    assert meta["use_target"] and steer == pytest.approx(TURN_GAIN_FIRST_STEP * -0.5)
    # the same direction but 20 m ahead: the waypoints keep the wheel
    _, steer_far, _, meta_far = WaypointTracker(ControlConfig()).step(STRAIGHT, 3.0, (20.0, 20.0))
    assert not meta_far["use_target"] and steer_far == 0.0
    # a target with a smaller angle than the aim point is always used
    curve = np.array([[2.0, -1.0], [4.0, -2.0], [6.0, -3.0], [8.0, -4.0]])
    _, steer_t, _, meta_t = WaypointTracker(ControlConfig()).step(curve, 3.0, (30.0, 0.0))
    assert meta_t["use_target"] and steer_t == 0.0
    # control.target_fallback: false keeps the wheel with the waypoints in both cases
    own = ControlConfig(target_fallback=False)
    _, steer_n, _, meta_n = WaypointTracker(own).step(STRAIGHT, 3.0, (5.0, 5.0))
    assert not meta_n["use_target"] and steer_n == 0.0
    _, steer_c, _, meta_c = WaypointTracker(own).step(curve, 3.0, (30.0, 0.0))
    assert not meta_c["use_target"] and steer_c > 0.0  # the waypoints curve right


@pytest.mark.parametrize(
    "waypoints, speed, brake",
    [
        (np.array([[0.1, 0], [0.2, 0], [0.3, 0], [0.4, 0]]), 0.0, 1.0),  # desired 0.2 < 0.4
        (STRAIGHT, 4.5, 1.0),  # 4.5 / 4 = 1.125 > 1.1
        (STRAIGHT, 4.3, 0.0),  # 1.075: no brake, but no speed error either
    ],
)
def test_braking_cases(waypoints, speed, brake):
    throttle, _, got, meta = WaypointTracker(ControlConfig()).step(waypoints, speed, (20.0, 0.0))
    assert got == brake
    if brake:
        assert throttle == 0.0
    else:
        assert meta["delta"] == 0.0 and throttle == pytest.approx(0.0)


# --- Beta decoding ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "a, b, x",
    [
        (3.0, 2.0, 2.0 / 3.0),  # mode (a-1)/(a+b-2)
        (0.8, 5.5, 0.0),  # a <= 1 < b
        (2.0, 0.5, 1.0),  # b <= 1 < a
        (0.5, 0.5, 0.5),  # both <= 1: mean
        (0.2, 0.6, 0.25),
        (1.0, 1.0, 0.5),
    ],
)
def test_beta_points(a, b, x):
    assert float(beta_points(a, b)) == pytest.approx(x)


def test_decode_beta_action():
    c = decode_beta_action([3.0, 2.0], [2.0, 2.0])  # acc 2*(2/3)-1 = 1/3, steer 2*.5-1 = 0
    assert (c.throttle, c.steer, c.brake) == pytest.approx((1 / 3, 0.0, 0.0))
    c = decode_beta_action([0.8, 2.0], [5.5, 0.5])  # acc -1: full brake; steer +1 (right)
    assert (c.throttle, c.steer, c.brake) == pytest.approx((0.0, 1.0, 1.0))
    c = decode_beta_action([2.0, 0.5], [3.0, 3.0])  # acc 2*(1/3)-1 = -1/3 -> brake 1/3
    assert (c.throttle, c.steer, c.brake) == pytest.approx((0.0, -1.0, 1 / 3))
    with pytest.raises(ValueError, match="2 values"):
        decode_beta_action([1.0], [1.0])


def test_decode_beta_action_by_the_mean():
    # beta <= 1 < alpha: TCP's rule snaps to full lock; the mean 2/2.9 -> steer 2*0.69-1 = 0.38
    assert decode_beta_action([2.0, 2.0], [2.0, 0.9]).steer == pytest.approx(1.0)
    c = decode_beta_action([2.0, 2.0], [2.0, 0.9], rule="mean")
    assert (c.throttle, c.steer, c.brake) == pytest.approx((0.0, 2 * 2.0 / 2.9 - 1, 0.0))
    assert float(beta_points(3.0, 2.0, "mean")) == pytest.approx(0.6)  # not the mode 2/3
    with pytest.raises(ValueError, match="'tcp' or 'mean'"):
        beta_points(3.0, 2.0, "median")
    # mean_steer: TCP's rule on acc (Beta(2, 0.9) snaps to full throttle), the mean on steer
    c = decode_beta_action([2.0, 2.0], [0.9, 0.9], rule="mean_steer")
    assert (c.throttle, c.steer, c.brake) == pytest.approx((1.0, 2 * 2.0 / 2.9 - 1, 0.0))
    c = decode_beta_action([0.8, 2.0], [5.5, 2.0], rule="mean_steer")  # acc Beta(0.8, 5.5): brake 1
    assert (c.throttle, c.steer, c.brake) == pytest.approx((0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="'tcp', 'mean', 'mean_steer'"):
        decode_beta_action([2.0, 2.0], [2.0, 2.0], rule="mode")


# --- Prefer and the dynamic mix ---------------------------------------------------------------


def test_prefer_from_losses_hand_values_and_extremes():
    assert prefer_from_losses(1.0, 1.0) == pytest.approx(0.5)
    # 1 - e^1 / (e^1 + e^2) = e / (1 + e)
    assert prefer_from_losses(1.0, 2.0) == pytest.approx(math.e / (1 + math.e))
    assert prefer_from_losses(1.0, 2.0, k_c=2.0, k_w=1.0) == pytest.approx(0.5)
    assert prefer_from_losses(0.0, 1000.0) == 1.0  # control much surer: control branch
    assert prefer_from_losses(1000.0, 0.0) == 0.0  # waypoints much surer: tracker
    rng = np.random.default_rng(0)
    for lc, lw in rng.normal(0, 50, size=(200, 2)):
        assert 0.0 <= prefer_from_losses(lc, lw) <= 1.0


def test_mix_dynamic():
    ctrl, traj = Controls(0.5, 0.2, 0.0), Controls(0.3, -0.2, 0.0)
    out, info = mix_dynamic(ctrl, traj, 0.75, max_throttle=0.75)
    assert out.as_tuple() == pytest.approx((0.45, 0.1, 0.0))
    assert info == {"control_weight": 0.75, "branch": "ctrl"}
    out, info = mix_dynamic(ctrl, traj, 0.0, max_throttle=0.75)
    assert out.as_tuple() == pytest.approx(traj.as_tuple()) and info["branch"] == "traj"
    # mixed brake .6 * 1 = .6 > .5 zeroes the mixed throttle .4 * .7
    out, _ = mix_dynamic(Controls(0.0, 0.0, 1.0), Controls(0.7, 0.0, 0.0), 0.6, max_throttle=0.75)
    assert out.throttle == 0.0 and out.brake == pytest.approx(0.6)


def test_finalize_clips_everything():
    assert finalize(2.0, -3.0, 0.2, max_throttle=0.75).as_tuple() == (0.75, -1.0, 0.2)
    assert finalize(-1.0, 3.0, 7.0, max_throttle=0.75).as_tuple() == (0.0, 1.0, 1.0)


# --- TCP's fixed rule -------------------------------------------------------------------------


def test_turning_status_switches_after_more_than_ten_of_twenty():
    status = TurningStatus()
    for _ in range(10):
        status.update(-0.2)
    assert not status.turning  # exactly 10 above 0.1: not yet
    assert status.update(0.2)  # 11: turning
    for _ in range(10):
        status.update(0.05)  # window keeps 20: the last 10 of the 0.2s remain
    assert not status.turning
    status.update(0.3)  # 10 of the 20 above 0.1: still not turning
    assert not status.turning
    status.reset()
    assert len(status.history) == 0


def test_mix_tcp_weights_and_branch():
    ctrl, traj = Controls(0.5, 0.2, 0.0), Controls(0.3, -0.2, 0.0)
    out, info = mix_tcp(ctrl, traj, turning=False, alpha=0.3, max_throttle=0.75)
    assert out.as_tuple() == pytest.approx((0.36, -0.08, 0.0))  # .3 ctrl + .7 traj
    assert info["branch"] == "traj" and info["control_weight"] == pytest.approx(0.3)
    out, info = mix_tcp(ctrl, traj, turning=True, alpha=0.3, max_throttle=0.75)
    assert out.as_tuple() == pytest.approx((0.44, 0.08, 0.0))  # .7 ctrl + .3 traj
    assert info["branch"] == "ctrl"
    out, _ = mix_tcp(Controls(1.0, 0, 0), Controls(1.0, 0, 0), False, 0.3, max_throttle=0.75)
    assert out.throttle == 0.75


# --- route planner ----------------------------------------------------------------------------


def test_planner_pops_reached_points():
    planner = RoutePlanner(4.0, 50.0)
    planner.set_route([((0, 0), 4), ((3, 0), 4), ((6, 0), 4), ((10, 0), 1), ((20, 0), 4)])
    target, cmd = planner.run_step((0.0, 0.0))  # (3, 0) within 4 m: popped
    assert target.tolist() == [6.0, 0.0] and cmd == 4 and len(planner) == 4
    target, cmd = planner.run_step((5.5, 0.0))  # (6, 0) within 4 m; (10, 0) 4.5 m is not
    assert target.tolist() == [10.0, 0.0] and cmd == 1
    target, _ = planner.run_step((9.0, 0.0))
    assert target.tolist() == [20.0, 0.0] and len(planner) == 2
    target, _ = planner.run_step((19.0, 0.0))  # two points are always kept
    assert target.tolist() == [20.0, 0.0] and len(planner) == 2


def test_planner_looks_no_further_than_max_distance():
    route = [((0, 0), 4), ((30, 0), 4), ((60, 0), 4), ((1, 0), 4)]  # the route loops back
    near = RoutePlanner(4.0, 50.0)
    near.set_route(route)
    assert near.run_step((0.5, 0.0))[0].tolist() == [30.0, 0.0]  # (1, 0) is 60 m along: unseen
    far = RoutePlanner(4.0, 100.0)
    far.set_route(route)
    assert far.run_step((0.5, 0.0))[0].tolist() == [1.0, 0.0]


def test_planner_gps_and_single_point():
    assert gps_to_local(1e-4, 2e-4, (111324.60662786, 111319.490945)).tolist() == pytest.approx(
        [11.132460662786, 22.263898189]
    )
    planner = RoutePlanner(4.0, 50.0, gps_scale=(100000.0, 50000.0))
    planner.set_route([((1e-4, 2e-4), -1)], gps=True)
    target, cmd = planner.run_step((0.0, 0.0))
    assert target.tolist() == pytest.approx([10.0, 10.0]) and cmd == -1
    with pytest.raises(ValueError, match="unknown RoadOption"):
        planner.set_route([((0, 0), 9)])
