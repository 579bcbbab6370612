"""The drone model, the PID follower of the parking thesis, and the step-response figures."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from skygraph.datasets.drone import (
    DisturbanceConfig,
    DroneDynamicsConfig,
    DroneState,
    FollowCamera,
    FollowerConfig,
    MarkerFollower,
    MeasurementNoise,
    MarkerObservation,
    PidConfig,
    PidController,
    SimulationConfig,
    VelocityCommand,
    follow_trajectory,
    observe_marker,
    sample_disturbance,
    step,
    step_response_metrics,
    site_T_cam_from_drone,
)

ROOT = Path(__file__).resolve().parents[1]
NO_LAG = DroneDynamicsConfig(velocity_tau_s=0.0, vertical_tau_s=0.0, yaw_rate_tau_s=0.0)


def fly(state, command, duration_s, dt_s, dynamics=DroneDynamicsConfig(), disturbance=None):
    for _ in range(round(duration_s / dt_s)):
        state = step(state, command, dt_s, dynamics, disturbance)
    return state


# --- kinematics -------------------------------------------------------------


def test_constant_command_from_rest_follows_the_first_order_lag_exactly():
    yaw = math.radians(30)
    start = DroneState(0.0, 1.0, 2.0, yaw, 10.0)
    command = VelocityCommand(forward_mps=2.0, left_mps=-1.0, up_mps=0.5)
    tau, T = 0.4, 3.0
    dynamics = DroneDynamicsConfig(velocity_tau_s=tau, vertical_tau_s=tau)
    # distance covered by v(1 - exp(-t/tau)) over T
    covered = T - tau * (1 - math.exp(-T / tau))
    body = np.array([2.0, -1.0]) * covered
    world = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]) @ body
    for dt in (0.01, 0.5, T):  # exact integration: any step size gives the same answer
        end = fly(start, command, T, dt, dynamics)
        np.testing.assert_allclose([end.px_m, end.py_m], [1.0 + world[0], 2.0 + world[1]], atol=1e-9)
        assert end.height_m == pytest.approx(10.0 + 0.5 * covered, abs=1e-9)
        assert end.yaw_rad == pytest.approx(yaw)
        assert end.forward_mps == pytest.approx(2.0 * (1 - math.exp(-T / tau)), abs=1e-12)
        assert end.t_s == pytest.approx(T)


def test_constant_forward_speed_and_yaw_rate_trace_the_exact_circle():
    v, rate_dps = 2.0, 20.0
    radius = v / math.radians(rate_dps)
    start = DroneState(0.0, 0.0, 0.0, 0.0, 10.0, forward_mps=v, yaw_rate_dps=rate_dps)
    end = fly(start, VelocityCommand(forward_mps=v, yaw_rate_dps=rate_dps), 6.0, 0.5, NO_LAG)
    heading = math.radians(rate_dps * 6.0)
    # counter-clockwise circle about (0, radius)
    np.testing.assert_allclose([end.px_m, end.py_m], [radius * math.sin(heading), radius * (1 - math.cos(heading))], atol=1e-9)
    assert end.yaw_rad == pytest.approx(heading)


def test_virtual_stick_limits_clamp_the_achieved_velocities():
    dynamics = DroneDynamicsConfig(max_horizontal_mps=5.0, max_vertical_mps=2.0, max_yaw_rate_dps=60.0)
    start = DroneState(0.0, 0.0, 0.0, 0.0, 10.0)
    end = fly(start, VelocityCommand(50.0, -50.0, 10.0, 500.0), 10.0, 0.05, dynamics)
    assert end.forward_mps == pytest.approx(5.0, abs=1e-6)
    assert end.left_mps == pytest.approx(-5.0, abs=1e-6)
    assert end.up_mps == pytest.approx(2.0, abs=1e-6)
    assert end.yaw_rate_dps == pytest.approx(60.0, abs=1e-6)


def test_step_rejects_negative_time():
    with pytest.raises(ValueError, match="dt_s"):
        step(DroneState(0.0, 0.0, 0.0, 0.0, 10.0), VelocityCommand(), -0.1)


# --- camera -----------------------------------------------------------------


def test_nadir_camera_convention():
    T = site_T_cam_from_drone(DroneState(0.0, 4.0, -2.0, 0.0, 12.0))
    R = T[:3, :3]
    np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)  # image right = drone's right
    np.testing.assert_allclose(R[:, 1], [-1, 0, 0], atol=1e-12)  # image down = drone's back
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # optical axis straight down
    np.testing.assert_allclose(T[:3, 3], [4.0, -2.0, 12.0])
    assert np.linalg.det(R) == pytest.approx(1.0)

    camera = FollowCamera(fx_px=1000.0, width_px=1920, height_px=1080)
    for yaw_deg in (0.0, 90.0, -135.0):
        yaw = math.radians(yaw_deg)
        drone = DroneState(0.0, 0.0, 0.0, yaw, 10.0)
        forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        ahead = observe_marker(drone, 2.0 * forward, yaw, camera)
        assert ahead.offset_v_px == pytest.approx(-200.0) and ahead.offset_u_px == pytest.approx(0.0, abs=1e-9)
        on_left = observe_marker(drone, 2.0 * left, yaw, camera)
        assert on_left.offset_u_px == pytest.approx(-200.0) and on_left.offset_v_px == pytest.approx(0.0, abs=1e-9)


def test_forward_camera_looks_along_the_heading():
    T = site_T_cam_from_drone(np.array([0.0, 0.0, math.pi / 2, 5.0]), camera_pitch_down=False)
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_marker_yaw_in_image_is_its_heading_relative_to_the_drone():
    camera = FollowCamera()
    drone = DroneState(0.0, 0.0, 0.0, math.radians(10.0), 10.0)
    seen = observe_marker(drone, np.array([0.0, 0.0, 1.45]), math.radians(40.0), camera)
    assert seen.yaw_in_image_deg == pytest.approx(30.0)
    seen = observe_marker(drone, np.array([0.0, 0.0, 1.45]), math.radians(10.0 - 170.0), camera)
    assert seen.yaw_in_image_deg == pytest.approx(-170.0)
    assert observe_marker(drone, np.array([30.0, 0.0, 1.45]), 0.0, camera) is None  # out of view


# --- PID --------------------------------------------------------------------


def test_dead_band_gives_no_proportional_or_integral_action():
    pid = PidController(PidConfig(kp=2.0, ki=1.0, dead_band=5.0))
    for _ in range(50):
        assert pid.update(0.0, 4.9, 0.1) == 0.0
    assert pid.integral == 0.0
    assert pid.update(0.0, -6.0, 0.1) == pytest.approx(2.0 * 6.0 + 1.0 * 0.6)


def test_anti_windup_lets_the_output_reverse_at_once():
    pid = PidController(PidConfig(kp=1.0, ki=1.0, output_limit=1.0))
    for _ in range(1000):  # 100 s pinned at the limit
        assert pid.update(10.0, 0.0, 0.1) == 1.0
    assert abs(pid.integral) <= 1.0  # a naive integrator would hold 1000
    assert pid.update(0.0, 0.5, 0.1) < 0.0  # error reversed: so does the output


def test_output_saturates_symmetrically():
    pid = PidController(PidConfig(kp=10.0, output_limit=2.5))
    assert pid.update(0.0, -100.0, 0.1) == 2.5
    assert pid.update(0.0, 100.0, 0.1) == -2.5


def test_derivative_acts_on_the_measurement_not_the_setpoint():
    pid = PidController(PidConfig(kp=0.0, kd=2.0))
    pid.update(0.0, 1.0, 0.1)
    assert pid.update(50.0, 1.0, 0.1) == 0.0  # setpoint jump: no kick
    assert pid.update(50.0, 1.3, 0.1) == pytest.approx(-2.0 * 3.0)  # measurement rising at 3/s


def test_angle_loop_takes_the_short_way_round():
    pid = PidController(PidConfig(kp=1.0, kd=0.5), wrap_deg=True)
    assert pid.update(179.0, -179.0, 0.1) == pytest.approx(-2.0)
    # -179 -> 179 is a 2 deg turn clockwise (-20 deg/s), not 358 deg the other way
    assert pid.update(179.0, 179.0, 0.1) == pytest.approx(-0.5 * -20.0)


def test_follower_flies_towards_the_marker_and_hovers_without_it():
    follower = MarkerFollower(FollowerConfig())
    # marker right of and below the image centre, turned ccw, drone too low
    command = follower.update(MarkerObservation(200.0, 100.0, 30.0, 8.0), 0.1)
    assert command.left_mps < 0  # fly right
    assert command.forward_mps < 0  # fly back
    assert command.yaw_rate_dps > 0  # turn ccw
    assert command.up_mps > 0  # climb
    assert follower.update(None, 0.1) == VelocityCommand()


# --- closed loop ------------------------------------------------------------


def still_marker(duration_s=20.0, rate_hz=30.0):
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    return t, np.zeros((t.size, 3))


def test_follower_settles_on_a_lateral_step_without_excessive_overshoot():
    t, marker = still_marker()
    result = follow_trajectory(marker, t, SimulationConfig(), initial=DroneState(0.0, 0.0, 3.0, 0.0, 10.0))
    covered = 3.0 - result.poses[:, 1]
    metrics = step_response_metrics(t, covered, final=3.0)
    assert result.visible.all()
    assert abs(result.poses[-1, 1]) < 0.1  # within the 5 px dead band (4 cm) plus a margin
    assert metrics.overshoot_pct < 10.0
    assert metrics.rise_time_s < 4.0


def test_follower_settles_on_a_joint_step():
    t, marker = still_marker(25.0)
    initial = DroneState(0.0, 3.0, 3.0, math.radians(-90.0), 10.0)
    result = follow_trajectory(marker, t, SimulationConfig(), initial=initial)
    end = result.poses[-1]
    assert np.hypot(end[0], end[1]) < 0.1
    assert abs(math.degrees(end[2])) < 3.0  # 2 deg dead band
    for axis in (0, 1):
        assert step_response_metrics(t, 3.0 - result.poses[:, axis], final=3.0).overshoot_pct < 15.0


def car_path(rate_hz=30.0):
    """Drive 12 m at 1.5 m/s, turn 90 deg left on a 6 m radius, reverse 5 m at 0.8 m/s."""
    parts_t, parts = [], []
    t = np.arange(0.0, 8.0, 1 / rate_hz)
    parts.append(np.stack([1.5 * t, 0 * t, 0 * t], axis=1))
    parts_t.append(t)
    arc_time = (math.pi / 2 * 6.0) / 1.5
    s = np.arange(1 / rate_hz, arc_time, 1 / rate_hz)
    heading = 1.5 * s / 6.0
    parts.append(np.stack([12.0 + 6.0 * np.sin(heading), 6.0 * (1 - np.cos(heading)), heading], axis=1))
    parts_t.append(8.0 + s)
    end = np.array([18.0, 6.0, math.pi / 2])
    r = np.arange(1 / rate_hz, 5.0 / 0.8 + 4.0, 1 / rate_hz)
    back = np.minimum(0.8 * r, 5.0)
    parts.append(np.stack([end[0] + 0 * r, end[1] - back, end[2] + 0 * r], axis=1))
    parts_t.append(8.0 + arc_time + r)
    return np.concatenate(parts_t), np.concatenate(parts)


def test_follower_keeps_a_manoeuvring_car_in_view_in_gusty_air(rng):
    t, marker = car_path()
    config = SimulationConfig(disturbance=DisturbanceConfig(), noise=MeasurementNoise())
    result = follow_trajectory(marker, t, config, rng)
    assert result.visible.all()
    distance = np.hypot(result.poses[:, 0] - marker[:, 0], result.poses[:, 1] - marker[:, 1])
    assert distance.max() < 2.2
    assert distance[-30:].max() < 0.5  # parked: back on top of the marker
    yaw_error = np.degrees(np.angle(np.exp(1j * (result.poses[:, 2] - marker[:, 2]))))
    assert np.abs(yaw_error).max() < 15.0
    assert np.all(np.abs(result.poses[:, 3] - 10.0) < 1.0)
    assert np.all(np.abs(result.commands[:, :2]) <= 2.0 + 1e-12)  # the follower's own limit


def test_same_seed_same_flight():
    t, marker = car_path()
    config = SimulationConfig(disturbance=DisturbanceConfig(), noise=MeasurementNoise())
    a = follow_trajectory(marker[:300], t[:300], config, np.random.default_rng(5))
    b = follow_trajectory(marker[:300], t[:300], config, np.random.default_rng(5))
    np.testing.assert_array_equal(a.poses, b.poses)


def test_gains_scale_with_the_focal_length():
    t, marker = still_marker(15.0)
    initial = DroneState(0.0, 0.0, 3.0, 0.0, 10.0)
    big = follow_trajectory(marker, t, SimulationConfig(), initial=initial)
    small_camera = FollowCamera(fx_px=533.0, width_px=960, height_px=540)
    small = SimulationConfig(camera=small_camera, follower=FollowerConfig().for_focal_length(533.0))
    small_run = follow_trajectory(marker, t, small, initial=initial)
    m_big = step_response_metrics(t, 3.0 - big.poses[:, 1])
    m_small = step_response_metrics(t, 3.0 - small_run.poses[:, 1])
    assert m_small.rise_time_s == pytest.approx(m_big.rise_time_s, abs=0.05)


def test_follow_trajectory_rejects_malformed_input():
    t, marker = still_marker(2.0)
    with pytest.raises(ValueError, match="target_xy_yaw"):
        follow_trajectory(marker[:, :2], t)
    with pytest.raises(ValueError, match="t_s"):
        follow_trajectory(marker, t[:-1])
    with pytest.raises(ValueError, match="increasing"):
        follow_trajectory(marker, t[::-1].copy())
    with pytest.raises(ValueError, match="rng"):
        follow_trajectory(marker, t, SimulationConfig(disturbance=DisturbanceConfig()))


# --- disturbance ------------------------------------------------------------


def test_altitude_wander_stays_within_its_bound_and_does_wander(rng):
    disturbance = sample_disturbance(DisturbanceConfig(altitude_wander_m=1.0), rng)
    times = np.arange(0.0, 900.0, 0.5)
    height = np.array([disturbance.displacement(0.0, t)[3] for t in times])
    assert np.abs(height).max() <= 1.0
    assert height.max() - height.min() > 0.3


def test_disturbance_integrates_exactly_and_has_the_configured_gust_rms(rng):
    config = DisturbanceConfig(gust_rms_mps=0.2, drift_mps=0.0)
    disturbance = sample_disturbance(config, rng)
    a, b = disturbance.displacement(3.0, 4.2), disturbance.displacement(4.2, 7.0)
    np.testing.assert_allclose(a + b, disturbance.displacement(3.0, 7.0), atol=1e-12)
    dt = 0.05
    velocity = np.array([disturbance.displacement(t, t + dt)[:2] / dt for t in np.arange(0.0, 2000.0, dt)])
    assert np.sqrt(np.mean(velocity**2, axis=0)) == pytest.approx([0.2, 0.2], rel=0.15)


# --- step-response figures --------------------------------------------------


def test_step_metrics_of_a_first_order_response():
    tau = 0.7
    t = np.linspace(0.0, 10.0, 2001)
    m = step_response_metrics(t, 2.0 * (1 - np.exp(-t / tau)), final=2.0)
    assert m.rise_time_s == pytest.approx(tau * math.log(9.0), abs=1e-3)
    assert m.settling_time_s == pytest.approx(tau * math.log(50.0), abs=1e-3)
    assert m.overshoot_pct == 0.0


def second_order(t, zeta, wn):
    wd = wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))


def test_step_metrics_of_an_underdamped_second_order_response():
    zeta, wn = 0.5, 2.0
    wd = wn * math.sqrt(1 - zeta**2)
    t = np.arange(0.0, 12.0, 0.01)
    m = step_response_metrics(t, 3.0 * second_order(t, zeta, wn), final=3.0)

    assert m.overshoot_pct == pytest.approx(100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), abs=0.01)
    assert m.peak_time_s == pytest.approx(math.pi / wd, abs=0.01)
    assert m.peak == pytest.approx(3.0 * (1 + m.overshoot_pct / 100), abs=1e-6)
    f = lambda level: (lambda s: second_order(np.array(s), zeta, wn) - level)  # noqa: E731
    t10, t90 = brentq(f(0.1), 0.0, math.pi / wd), brentq(f(0.9), 0.0, math.pi / wd)
    assert m.rise_time_s == pytest.approx(t90 - t10, abs=1e-3)
    # the last entry into the 2 % band, found on a fine grid
    fine = np.arange(0.0, 12.0, 1e-5)
    last_out = fine[np.nonzero(np.abs(second_order(fine, zeta, wn) - 1) > 0.02)[0][-1]]
    assert m.settling_time_s == pytest.approx(last_out, abs=2e-3)


def test_step_metrics_do_not_depend_on_the_sign_or_offset_of_the_step():
    t = np.arange(0.0, 12.0, 0.01)
    up = step_response_metrics(t, second_order(t, 0.4, 1.5))
    down = step_response_metrics(t, 5.0 - 90.0 * second_order(t, 0.4, 1.5))
    assert down.rise_time_s == pytest.approx(up.rise_time_s)
    assert down.settling_time_s == pytest.approx(up.settling_time_s)
    assert down.overshoot_pct == pytest.approx(up.overshoot_pct)


def test_unsettled_and_unrisen_responses_report_none():
    t = np.linspace(0.0, 5.0, 501)
    m = step_response_metrics(t, 0.5 * t / 5.0, final=1.0)
    assert m.rise_time_s is None and m.settling_time_s is None
    with pytest.raises(ValueError, match="zero size"):
        step_response_metrics(t, np.zeros_like(t))


@pytest.mark.slow
def test_controller_steps_script_writes_figures_and_null_thesis_values(tmp_path):
    run = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "controller_steps.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr
    report = json.loads((tmp_path / "controller_steps.json").read_text())
    assert (tmp_path / "controller_steps.png").stat().st_size > 10_000
    assert report["thesis_table_3_2"]["available"] is False
    assert set(report["tests"]) == {"x", "y", "yaw", "joint"}
    assert set(report["tests"]["joint"]) == {"x", "y", "yaw"}
    for axes in report["tests"].values():
        for entry in axes.values():
            assert all(value is None for value in entry["thesis"].values())
            ours = entry["ours"]
            assert 0 < ours["rise_time_s"] < ours["settling_time_s"]
            assert 0 <= ours["overshoot_pct"] < 15.0
