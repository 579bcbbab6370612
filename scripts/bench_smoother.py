"""Timings and accuracy behind the smoother's design (estimation/smoother.py).

    .venv/bin/python scripts/bench_smoother.py [--frames 1000 3000 15000] [--out results/bench_smoother.json]

1. Cost of one linearisation per marker corner, for the ways GTSAM can project
   a corner of a moving marker through Cal3DS2:
   - bearing_range (chosen): GenericProjectionFactorCal3DS2 on a site corner
     point + BearingRangeFactor3D tying it to the marker pose;
   - reference_frame: the same, tied by ReferenceFrameFactorPoint3Pose3 to a
     shared local-corner variable;
   - planar_projection: PlanarProjectionFactor3 (inverse planar marker pose,
     camera as its offset, calibration variable), one factor per corner;
   - custom: a Python CustomFactor projecting site_T_marker * corner.
2. Scaling with flight length on a long synthetic observation stream
   (tests/test_smoother.py's generator: a drone hovering at 20 m over 6 feature
   markers, a roller weaving in place so that every frame carries the same
   observations): the smoother's stages run as smooth() runs them, CPU and wall
   time of each, per frame, and as ratios of the longest flight's per-frame
   cost to the shortest's (1 = linear in flight length); the nested-dissection
   ordering (skygraph.estimation.ordering) against COLAMD and plain time order (one
   elimination, one LM iteration, the largest clique); the covariance
   recursion (skygraph.estimation.covariance) against gtsam.Marginals queried for the
   same keys, its speedup and the relative error of every std. The longest
   flight also runs smooth() end to end (chunked, skygraph.estimation.chunking), with
   its chunk workers forked beside the solve and again inline, and is
   compared with the whole-flight solve: estimates apart in sigmas, std ratios.

The machine is shared: CPU seconds (this process's and its forked children's)
are reported beside every wall time, with the load average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skygraph.estimation import covariance, factors, graph as graphs, keys, lm, noise, ordering  # noqa: E402
from skygraph.estimation import smoother, states  # noqa: E402
from skygraph.estimation.types import SmootherOptions  # noqa: E402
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
            site_point = marker.transformFrom(c)
            values.insert(key, site_point)
            graph.add(gtsam.GenericProjectionFactorCal3DS2(camera.project(site_point), PIXEL, keys.camera_key(i), key, CAL))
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
            site_point = marker.transformFrom(c)
            values.insert(key, site_point)
            graph.add(gtsam.ReferenceFrameFactorPoint3Pose3(q[k], keys.target_pose_key(0, i), key, tie))
            graph.add(gtsam.GenericProjectionFactorCal3DS2(camera.project(site_point), PIXEL, keys.camera_key(i), key, CAL))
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


def _children_cpu_s() -> float:
    """CPU seconds of this process's finished children (the chunked solve's forked workers)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _clock() -> tuple[float, float, float]:
    return time.perf_counter(), time.process_time(), _children_cpu_s()


def _since(started: tuple[float, float, float]) -> dict:
    """Wall and CPU seconds since `started`, the CPU of this process and of its children."""
    children = _children_cpu_s() - started[2]
    own = time.process_time() - started[1]
    report = {"wall_s": time.perf_counter() - started[0], "cpu_s": own + children}
    if children > 0:
        report.update(cpu_parent_s=own, cpu_children_s=children)
    return report


def _max_clique_dim(tree) -> int:
    largest, stack = 0, list(tree.roots())
    while stack:
        clique = stack.pop()
        conditional = clique.conditional()
        largest = max(largest, conditional.R().shape[0] + conditional.S().shape[1])
        stack.extend(clique[i] for i in range(clique.nrChildren()))
    return largest


def _flight(n_frames: int):
    rng = np.random.default_rng(11)
    return make_flight(rng, n_frames, pixel_sigma=0.3, survey_sigma=0.05, target_speed=0.0)


def _accuracy(result, flight) -> dict:
    cam = np.array([c.site_t_cam - flight.site_T_cam[c.frame][:3, 3] for c in result.cameras])
    target = np.array([s.site_t_target - flight.target_path[s.frame] for s in result.targets[0].states]) \
        if result.targets else np.zeros((0, 3))
    features = np.array([f.site_t_marker - flight.true_markers[f.marker_id][:3, 3] for f in result.features])
    survey = np.array([m.site_t_marker - flight.true_markers[m.marker_id][:3, 3] for m in flight.site.feature_markers])
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else float("nan")  # noqa: E731
    report = {"rms_camera_m": rms(cam), "rms_target_m": rms(target), "rms_feature_m": rms(features),
              "rms_survey_m": rms(survey)}
    if result.targets and result.targets[0].states[0].cov_site_t_target is not None:
        z = np.concatenate([(s.site_t_target - flight.target_path[s.frame])[:2] / s.std_m[:2]
                            for s in result.targets[0].states])
        report["target_within_1sigma"] = float(np.mean(np.abs(z) < 1))
    return report


def bench_scaling(n_frames: int, marginals: bool, orderings: bool, keep_states: bool = False) -> dict:
    """The smoother's stages on one flight, each timed (wall and CPU); with
    `keep_states`, the whole-flight solve's states and stds under "_states" (for
    the chunked end-to-end run to be compared with; not written out)."""
    flight = _flight(n_frames)
    options = SmootherOptions(pixel_sigma_px=0.3)
    started = _clock()
    problem = graphs.index_problem(flight.frames, flight.site, CAMERA, options)
    initial = graphs.initial_values(problem, None, options)
    graph, _ = graphs.build_graph(problem, initial, options)
    stages = {"build": _since(started)}

    started = _clock()
    outcome = lm.optimise(graph, initial, options, ordering.flight_ordering(problem, initial))
    status, reason, values, iterations = outcome.status, outcome.reason, outcome.values, outcome.iterations
    stages["optimise"] = {**_since(started), "iterations": iterations, "status": status, "reason": reason}
    stages["optimise"]["final_error"] = graph.error(values)

    started = _clock()
    ours = states.reported_covariances(graph, values, problem)
    stages["covariance"] = {**_since(started), "keys": len(ours)}

    report = {"frames": n_frames, "corners": 4 * len(problem.observations), "variables": values.size(),
              "factors": graph.size(), "stages": stages}
    if marginals:
        started = _clock()
        full = gtsam.Marginals(graph, values)
        reference = {key: full.marginalCovariance(key) for key in ours}
        stages["marginals"] = _since(started)
        del full
        errors = np.concatenate([np.abs(np.sqrt(np.diag(ours[k])) / np.sqrt(np.diag(reference[k])) - 1)
                                 for k in ours])
        report["std_vs_marginals"] = {"max_relative_error": float(errors.max()),
                                      "p99_relative_error": float(np.percentile(errors, 99)), "stds": len(errors)}
        report["covariance_speedup_wall"] = stages["marginals"]["wall_s"] / stages["covariance"]["wall_s"]
        report["covariance_speedup_cpu"] = stages["marginals"]["cpu_s"] / stages["covariance"]["cpu_s"]

    if orderings:
        report["orderings"] = bench_orderings(problem, graph, initial, values)
    if keep_states:
        report["_states"] = _whole_states(problem, values, ours)
    per_frame = {name: 1e3 * stage["cpu_s"] / n_frames for name, stage in stages.items()}
    per_frame["optimise_per_iteration"] = per_frame["optimise"] / max(stages["optimise"]["iterations"], 1)
    for name, timing in report.get("orderings", {}).items():
        per_frame[f"eliminate_{name}"] = timing["eliminate_cpu_ms_per_frame"]
        if "lm_iteration_cpu_ms_per_frame" in timing:
            per_frame[f"lm_iteration_{name}"] = timing["lm_iteration_cpu_ms_per_frame"]
    report["cpu_ms_per_frame"] = per_frame
    return report


def bench_orderings(problem, graph, initial, values, repeats: int = 2) -> dict:
    """Elimination orderings compared on the same graph, interleaved and the best of
    `repeats` kept (the machine is shared): CPU of one elimination of the graph
    linearised at the optimum, of one LM iteration from the initial guess (COLAMD
    and the flight ordering only: plain time order is too slow on long flights to
    iterate with), and the largest clique."""
    n_frames = len(problem.camera_frames)
    linear = graph.linearize(values)
    candidates = {
        "flight": ordering.flight_ordering(problem, values),
        "colamd": gtsam.Ordering.ColamdNonlinearFactorGraph(graph),
        "time": ordering.flight_ordering(problem, values, leaf_frames=n_frames + 1),
    }
    eliminate = {name: float("inf") for name in candidates}
    iterate = {name: float("inf") for name in ("flight", "colamd")}
    largest = {}
    for _ in range(repeats):
        for name, elimination in candidates.items():
            started = time.process_time()
            tree = linear.eliminateMultifrontal(elimination)
            eliminate[name] = min(eliminate[name], time.process_time() - started)
            largest[name] = _max_clique_dim(tree)
            del tree
        for name in iterate:
            params = gtsam.LevenbergMarquardtParams()
            params.setOrdering(candidates[name])
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
            started = time.process_time()
            optimizer.iterate()
            optimizer.iterate()
            iterate[name] = min(iterate[name], (time.process_time() - started) / 2)
    report = {}
    for name in candidates:
        report[name] = {"eliminate_cpu_ms_per_frame": 1e3 * eliminate[name] / n_frames, "max_clique_dim": largest[name]}
        if name in iterate:
            report[name]["lm_iteration_cpu_ms_per_frame"] = 1e3 * iterate[name] / n_frames
    return report


def _whole_states(problem, values, covariances) -> dict:
    """Site positions and their stds (m) of every camera and of the first target,
    from the whole-flight solve, by frame."""
    def position_std(key):
        pose = values.atPose3(key)
        return pose.translation(), np.sqrt(np.diag(covariance.translation_cov_site(pose, covariances[key])))

    cameras = {f: position_std(keys.camera_key(f)) for f in problem.camera_frames}
    t = min(problem.target_frames) if problem.target_frames else None
    targets = {f: position_std(keys.target_pose_key(t, f)) for f in problem.target_frames.get(t, ())}
    return {"cameras": cameras, "targets": targets}


def _against_whole(result, whole: dict) -> dict:
    """The chunked solve against the whole-flight one: estimates apart in the whole
    flight's sigmas, and std ratios (chunked / whole), for cameras and the target."""
    report = {}
    chunked = {"cameras": {c.frame: (c.site_t_cam, np.sqrt(np.diag(c.cov_site_t_cam))) for c in result.cameras},
               "targets": {s.frame: (s.site_t_target, s.std_m) for s in result.targets[0].states}
               if result.targets else {}}
    for kind in ("cameras", "targets"):
        frames = sorted(set(chunked[kind]) & set(whole[kind]))
        if not frames:
            continue
        apart = np.array([np.abs(chunked[kind][f][0] - whole[kind][f][0]) / whole[kind][f][1] for f in frames])
        ratio = np.array([chunked[kind][f][1] / whole[kind][f][1] for f in frames])
        report[kind] = {"frames": len(frames), "max_sigmas_apart": float(apart.max()),
                        "median_sigmas_apart": float(np.median(apart)), "p99_sigmas_apart": float(np.percentile(apart, 99)),
                        "std_ratio_min": float(ratio.min()), "std_ratio_median": float(np.median(ratio)),
                        "std_ratio_max": float(ratio.max())}
    return report


def bench_end_to_end(n_frames: int, whole: dict | None, parallel: bool | None = None) -> dict:
    """smooth() with per-frame std, as the CLI runs it (chunked; `parallel` as
    smooth() takes it: None, a forked worker when there is a second core); against
    the whole-flight solve's states when given."""
    flight = _flight(n_frames)
    load = os.getloadavg()
    started = _clock()
    result = smoother.smooth(flight.frames, flight.site, CAMERA, SmootherOptions(pixel_sigma_px=0.3),
                             parallel=parallel)
    report = {"frames": n_frames, "parallel": parallel, "status": result.status, "reason": result.reason,
              "iterations": result.iterations, **_since(started), "load_average_before": load,
              "load_average_after": os.getloadavg(), "timings_wall_s": dict(result.timings_s),
              **_accuracy(result, flight)}
    if whole is not None:
        report["against_whole_flight"] = _against_whole(result, whole)
    return report


def _ratios(flights: list[dict]) -> dict:
    """Per-frame CPU cost of the longest flight over the shortest's (1: linear)."""
    short, long = flights[0], flights[-1]
    return {f"{name}_{long['frames']}_over_{short['frames']}": long["cpu_ms_per_frame"][name] / value
            for name, value in short["cpu_ms_per_frame"].items() if name in long["cpu_ms_per_frame"]}


def _machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "gtsam": getattr(gtsam, "__version__", "?"), "numpy": np.__version__}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[1000, 3000, 15000])
    parser.add_argument("--marginals-up-to", type=int, default=15000,
                        help="compare with gtsam.Marginals on flights up to this many frames")
    parser.add_argument("--orderings-up-to", type=int, default=15000,
                        help="compare elimination orderings on flights up to this many frames")
    parser.add_argument("--no-end-to-end", action="store_true", help="skip smooth() on the longest flight")
    parser.add_argument("--no-inline", action="store_true",
                        help="skip the end-to-end run again with the chunk workers inline (one core)")
    parser.add_argument("--skip-factors", action="store_true", help="skip the per-corner factor comparison")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench_smoother.json")
    args = parser.parse_args(argv)
    frames = sorted(args.frames)
    report = {"machine": _machine(), "load_average_before": os.getloadavg()}
    if not args.skip_factors:
        report["factor_linearise"] = bench_factors()
        print(json.dumps(report["factor_linearise"], indent=1), file=sys.stderr)
    report["flights"] = []
    whole = None
    for n in frames:
        flight = bench_scaling(n, marginals=n <= args.marginals_up_to, orderings=n <= args.orderings_up_to,
                               keep_states=n == frames[-1] and not args.no_end_to_end)
        whole = flight.pop("_states", None)
        print(json.dumps(flight, indent=1), file=sys.stderr)
        report["flights"].append(flight)
    if len(frames) > 1:
        report["per_frame_cpu_ratios"] = _ratios(report["flights"])
        print(json.dumps(report["per_frame_cpu_ratios"], indent=1), file=sys.stderr)
    if not args.no_end_to_end:
        report["end_to_end"] = bench_end_to_end(frames[-1], whole)
        print(json.dumps(report["end_to_end"], indent=1), file=sys.stderr)
        if not args.no_inline:
            report["end_to_end_inline"] = bench_end_to_end(frames[-1], None, parallel=False)
            print(json.dumps(report["end_to_end_inline"], indent=1), file=sys.stderr)
    report["load_average_after"] = os.getloadavg()
    report["gtsam_rigid_sigma_m"] = noise.RIGID_SIGMA_M
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
