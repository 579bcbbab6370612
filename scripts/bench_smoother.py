"""Timings and accuracy behind the smoother's design (estimation/smoother.py).

    .venv/bin/python scripts/bench_smoother.py [--frames 300 3000] [--out results/bench_smoother.json]

1. Cost of one linearisation per marker corner, for the ways GTSAM can project
   a corner of a moving marker through Cal3DS2:
   - bearing_range (chosen): GenericProjectionFactorCal3DS2 on a world corner
     point + BearingRangeFactor3D tying it to the marker pose;
   - reference_frame: the same, tied by ReferenceFrameFactorPoint3Pose3 to a
     shared local-corner variable (what the ticket suggested);
   - planar_projection: PlanarProjectionFactor3 (inverse planar marker pose,
     camera as its offset, calibration variable), one factor per corner;
   - custom: a Python CustomFactor projecting world_T_marker * corner.
2. The whole smoother on synthetic flights (tests/test_smoother.py's
   generator: hovering drone at 20 m, 6 feature markers, one roller), per
   iteration, with accuracy against truth.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimation import factors, keys, noise  # noqa: E402
from estimation.smoother import smooth  # noqa: E402
from estimation.types import SmootherOptions  # noqa: E402
from tests.test_smoother import CAMERA, make_flight  # noqa: E402

CAL = factors.cal3ds2(CAMERA)
PIXEL = gtsam.noiseModel.Isotropic.Sigma(2, 0.3)


def _scene(rng, n):
    """n marker observations: a camera 20 m above, a marker pose below it."""
    down = gtsam.Rot3(np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]))
    cams = [gtsam.Pose3(down, np.array([rng.normal(), rng.normal(), 20.0])) for _ in range(n)]
    markers = [factors.planar_pose(np.r_[rng.uniform(-5, 5, 2), 1.1], rng.uniform(-3, 3)) for _ in range(n)]
    return cams, markers


def _bearing_range(cams, markers):
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    local = factors.marker_corners_local(0.5)
    for i, (cam, marker) in enumerate(zip(cams, markers)):
        values.insert(keys.camera_key(i), cam)
        values.insert(keys.target_pose_key(0, i), marker)
        corner_keys = [keys.target_corner_key(0, i, k) for k in range(4)]
        graph.push_back(factors.rigid_corners(keys.target_pose_key(0, i), corner_keys, 0.5))
        camera = gtsam.PinholeCameraCal3DS2(cam, CAL)
        for key, c in zip(corner_keys, local):
            world = marker.transformFrom(c)
            values.insert(key, world)
            graph.add(gtsam.GenericProjectionFactorCal3DS2(camera.project(world), PIXEL, keys.camera_key(i), key, CAL))
    return graph, values


def _reference_frame(cams, markers):
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    local = factors.marker_corners_local(0.5)
    q = [gtsam.symbol("q", k) for k in range(4)]
    for k, c in enumerate(local):
        values.insert(q[k], c)
        graph.add(gtsam.PriorFactorPoint3(q[k], c, gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    tie = gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)
    for i, (cam, marker) in enumerate(zip(cams, markers)):
        values.insert(keys.camera_key(i), cam)
        values.insert(keys.target_pose_key(0, i), marker)
        camera = gtsam.PinholeCameraCal3DS2(cam, CAL)
        for k, c in enumerate(local):
            key = keys.target_corner_key(0, i, k)
            world = marker.transformFrom(c)
            values.insert(key, world)
            graph.add(gtsam.ReferenceFrameFactorPoint3Pose3(q[k], keys.target_pose_key(0, i), key, tie))
            graph.add(gtsam.GenericProjectionFactorCal3DS2(camera.project(world), PIXEL, keys.camera_key(i), key, CAL))
    return graph, values


def _planar_projection(cams, markers):
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    local = factors.marker_corners_local(0.5)
    values.insert(keys.calibration_key(), CAL)
    for i, (cam, marker) in enumerate(zip(cams, markers)):
        # wTc = FromPose2(marker_T_site planar) * site_T_cam; the landmark is the corner
        # in the marker frame, lifted by the marker height the planar inverse drops.
        inverse = marker.inverse()
        planar = gtsam.Pose2(inverse.x(), inverse.y(), inverse.rotation().yaw())
        values.insert(keys.target_pose_key(0, i), planar)
        values.insert(keys.camera_key(i), cam)
        camera = gtsam.PinholeCameraCal3DS2(cam, CAL)
        for c in local:
            landmark = c + np.array([0.0, 0.0, -inverse.z()])
            graph.add(gtsam.PlanarProjectionFactor3(keys.target_pose_key(0, i), keys.camera_key(i), keys.calibration_key(),
                                                    landmark, camera.project(marker.transformFrom(c)), PIXEL))
    return graph, values


def _custom(cams, markers):
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()

    def factor(cam_key, marker_key, corner, uv):
        def error(this, v, H):
            marker = v.atPose3(marker_key)
            d_marker = np.zeros((3, 6), order="F")
            point = marker.transformFrom(corner, d_marker, np.zeros((3, 3), order="F"))
            camera = gtsam.PinholeCameraCal3DS2(v.atPose3(cam_key), CAL)
            d_cam, d_point = np.zeros((2, 6), order="F"), np.zeros((2, 3), order="F")
            residual = camera.project(point, d_cam, d_point, np.zeros((2, 9), order="F")) - uv
            if H is not None:
                H[0], H[1] = d_cam, d_point @ d_marker
            return residual

        return gtsam.CustomFactor(PIXEL, gtsam.KeyVector([cam_key, marker_key]), error)

    for i, (cam, marker) in enumerate(zip(cams, markers)):
        values.insert(keys.camera_key(i), cam)
        values.insert(keys.target_pose_key(0, i), marker)
        camera = gtsam.PinholeCameraCal3DS2(cam, CAL)
        for c in factors.marker_corners_local(0.5):
            graph.add(factor(keys.camera_key(i), keys.target_pose_key(0, i), c, camera.project(marker.transformFrom(c))))
    return graph, values


def bench_factors(observations: int = 2000, repeats: int = 5) -> dict:
    rng = np.random.default_rng(7)
    cams, markers = _scene(rng, observations)
    out = {}
    for name, make in [("bearing_range", _bearing_range), ("reference_frame", _reference_frame),
                       ("planar_projection", _planar_projection), ("custom", _custom)]:
        graph, values = make(cams, markers)
        assert graph.error(values) < 1e-6, name  # every variant is exact at the truth
        best = float("inf")
        for _ in range(repeats):
            started = time.perf_counter()
            graph.linearize(values)
            best = min(best, time.perf_counter() - started)
        # One Gauss-Newton step (linearise, order, eliminate, solve), the cameras and
        # the calibration held by priors so that every variant is well posed.
        anchored = gtsam.NonlinearFactorGraph(graph)
        for i, cam in enumerate(cams):
            anchored.add(gtsam.PriorFactorPose3(keys.camera_key(i), cam, noise.pose_sigmas(1e-3, 1e-2)))
        if values.exists(keys.calibration_key()):
            anchored.add(gtsam.PriorFactorCal3DS2(keys.calibration_key(), CAL, gtsam.noiseModel.Isotropic.Sigma(9, 1e-3)))
        step = float("inf")
        for _ in range(repeats):
            started = time.perf_counter()
            anchored.linearize(values).optimize()
            step = min(step, time.perf_counter() - started)
        out[name] = {"linearise_us_per_corner": 1e6 * best / (4 * observations),
                     "gauss_newton_step_us_per_corner": 1e6 * step / (4 * observations),
                     "factors": graph.size(), "variables": values.size()}
    return out


def bench_flight(n_frames: int, covariance: bool) -> dict:
    rng = np.random.default_rng(11)
    flight = make_flight(rng, n_frames, pixel_sigma=0.3, survey_sigma=0.05, target_speed=0.1)
    options = SmootherOptions(pixel_sigma_px=0.3, compute_covariance=covariance)
    started = time.perf_counter()
    result = smooth(flight.frames, flight.site, CAMERA, options)
    wall = time.perf_counter() - started
    timings = dict(result.timings_s)
    cam = np.array([c.site_t_cam - flight.world_T_cam[c.frame][:3, 3] for c in result.cameras])
    target = np.array([s.site_t_target - flight.target_path[s.frame] for s in result.targets[0].states]) \
        if result.targets else np.zeros((0, 3))
    features = np.array([f.site_t_marker - flight.true_markers[f.marker_id][:3, 3] for f in result.features])
    survey = np.array([m.site_t_marker - flight.true_markers[m.marker_id][:3, 3] for m in flight.site.feature_markers])
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan")  # noqa: E731
    report = {
        "frames": n_frames, "status": result.status, "reason": result.reason, "iterations": result.iterations,
        "corners": result.corners, "wall_s": wall, **{f"{k}_s": v for k, v in timings.items()},
        "per_iteration_s": timings["optimise"] / max(result.iterations, 1),
        "rms_camera_m": rms(cam), "rms_target_m": rms(target), "rms_feature_m": rms(features),
        "rms_survey_m": rms(survey),
    }
    if covariance and result.targets:
        z = np.concatenate([(s.site_t_target - flight.target_path[s.frame])[:2] / s.std_m[:2]
                            for s in result.targets[0].states])
        report["target_within_1sigma"] = float(np.mean(np.abs(z) < 1))
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[300, 3000])
    parser.add_argument("--no-covariance-above", type=int, default=3000,
                        help="skip gtsam.Marginals for flights longer than this many frames")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench_smoother.json")
    args = parser.parse_args(argv)
    report = {"factor_linearise": bench_factors(), "flights": []}
    print(json.dumps(report["factor_linearise"], indent=1), file=sys.stderr)
    for n in args.frames:
        flight = bench_flight(n, covariance=n <= args.no_covariance_above)
        print(json.dumps(flight, indent=1), file=sys.stderr)
        report["flights"].append(flight)
    report["gtsam_rigid_sigma_m"] = noise.RIGID_SIGMA_M
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
