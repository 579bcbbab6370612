"""Marginal covariances by recursion down the Bayes tree of a flight-ordered
elimination (skygraph.estimation.covariance, skygraph.estimation.ordering), against gtsam.Marginals on short
synthetic flights (tests/test_smoother.py's generator, seeded pixel noise)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from skygraph.estimation import covariance, graph as graphs, keys, ordering
from skygraph.estimation.smoother import smooth
from skygraph.estimation.types import SmootherAids, SmootherOptions
from tests.test_graph_aids import _drone_fixes, ground_observation
from tests.test_smoother import CAMERA, make_flight

OPTIONS = SmootherOptions(pixel_sigma_px=0.3)


def _built(rng, n_frames, aids: bool = False, **flight_options):
    """(problem, graph, initial values) of a synthetic flight; with `aids`, ground
    homographies between a few frame pairs and the drone's GPS too."""
    flight = make_flight(rng, n_frames, pixel_sigma=0.3, survey_sigma=0.05, **flight_options)
    aided = SmootherAids()
    if aids:
        pairs = [(i, i + 1) for i in range(3, n_frames - 1, 7)] + [(n_frames - 1, 1)]
        aided = SmootherAids(homographies=[ground_observation(rng, flight, a, b, n=8) for a, b in pairs],
                             camera_gps=_drone_fixes(rng, flight, np.array([1.0, -2.0, 5.0]),
                                                     np.array([0.5, 0.5, 1.0])))
    problem = graphs.index_problem(flight.frames, flight.site, CAMERA, OPTIONS, aided)
    initial = graphs.initial_values(problem, None, OPTIONS)
    graph, _ = graphs.build_graph(problem, initial, OPTIONS)
    return problem, graph, initial


def _solved(rng, n_frames, aids: bool = False, **flight_options):
    """(problem, graph, values at the LM optimum, reported keys) of a synthetic flight."""
    problem, graph, initial = _built(rng, n_frames, aids, **flight_options)
    values = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
    wanted = [keys.camera_key(f) for f in problem.camera_frames]
    wanted += [keys.target_pose_key(t, f) for t, frames in problem.target_frames.items() for f in frames]
    wanted += [keys.feature_key(m) for m in problem.features_seen]
    return problem, graph, values, wanted


def _max_clique_dim(tree) -> int:
    largest, stack = 0, list(tree.roots())
    while stack:
        clique = stack.pop()
        conditional = clique.conditional()
        largest = max(largest, conditional.R().shape[0] + conditional.S().shape[1])
        stack.extend(clique[i] for i in range(clique.nrChildren()))
    return largest


@pytest.mark.parametrize("order, aids", [("flight", False), ("colamd", False), ("flight", True)])
def test_every_reported_covariance_equals_gtsam_marginals(rng, order, aids):
    problem, graph, values, wanted = _solved(rng, 60, aids, target_speed=0.5)
    elimination = ordering.flight_ordering(problem, values) if order == "flight" else None
    ours = covariance.marginal_covariances(graph, values, wanted, elimination)
    marginals = gtsam.Marginals(graph, values)
    assert set(ours) == set(wanted)
    worst_std = worst_entry = 0.0
    for key in wanted:
        reference = marginals.marginalCovariance(key)
        std_ratio = np.sqrt(np.diag(ours[key])) / np.sqrt(np.diag(reference))
        worst_std = max(worst_std, float(np.max(np.abs(std_ratio - 1))))
        worst_entry = max(worst_entry, float(np.max(np.abs(ours[key] - reference)) / np.max(np.abs(reference))))
    # One exact algorithm on the same linear system: only rounding differs.
    assert worst_std < 1e-6
    assert worst_entry < 1e-6


def test_smoother_std_equal_gtsam_marginals_for_cameras_targets_and_features(rng):
    flight = make_flight(rng, 40, pixel_sigma=0.3, survey_sigma=0.05, target_speed=0.5)
    result = smooth(flight.frames, flight.site, CAMERA, OPTIONS)
    problem = graphs.index_problem(flight.frames, flight.site, CAMERA, OPTIONS)
    graph, _ = graphs.build_graph(problem, graphs.initial_values(problem, None, OPTIONS), OPTIONS)
    # The reference at LM's optimum from the same start: the same point to well under a std.
    marginals_values = gtsam.LevenbergMarquardtOptimizer(
        graph, graphs.initial_values(problem, None, OPTIONS), gtsam.LevenbergMarquardtParams()).optimize()
    marginals = gtsam.Marginals(graph, marginals_values)
    for camera in result.cameras:
        reference = marginals.marginalCovariance(keys.camera_key(camera.frame))
        np.testing.assert_allclose(np.sqrt(np.diag(camera.covariance)), np.sqrt(np.diag(reference)), rtol=0.02)
    for state in result.targets[0].states:
        key = keys.target_pose_key(0, state.frame)
        pose = marginals_values.atPose3(key)
        R = pose.rotation().matrix()
        reference = R @ marginals.marginalCovariance(key)[3:, 3:] @ R.T
        np.testing.assert_allclose(state.std_m, np.sqrt(np.diag(reference)), rtol=0.02)


@pytest.mark.slow
def test_cliques_stay_the_same_size_as_the_flight_grows(rng):
    """The structure alone decides the cliques: the graph at its initial values is enough."""
    sizes = []
    for n_frames in (200, 800):
        problem, graph, initial = _built(rng, n_frames, target_speed=0.0)
        tree = graph.linearize(initial).eliminateMultifrontal(ordering.flight_ordering(problem, initial))
        sizes.append(_max_clique_dim(tree))
    assert sizes[1] == sizes[0]
    # A few frames' states plus the feature markers' corners (72), far below the flight's dimension.
    assert sizes[0] < 140


def test_flight_ordering_lists_every_variable_once_frame_by_frame_then_the_flight_wide_ones(rng):
    problem, _, values, _ = _solved(rng, 100, target_speed=0.5)
    elimination = ordering.flight_ordering(problem, values)
    order = [int(elimination.at(i)) for i in range(elimination.size())]
    assert sorted(order) == sorted(int(k) for k in values.keys())
    position = {key: i for i, key in enumerate(order)}
    flight_wide = [position[keys.feature_key(m)] for m in problem.features_seen]
    flight_wide += [position[keys.feature_corner_key(m, k)] for m in problem.features_seen for k in range(4)]
    frame_states = [position[keys.camera_key(f)] for f in problem.camera_frames]
    frame_states += [position[keys.target_velocity_key(0, f)] for f in problem.target_frames[0]]
    assert min(flight_wide) > max(frame_states)
    for frame in problem.camera_frames:
        # A frame's states together: its corners, the camera, then the target.
        assert position[keys.target_pose_key(0, frame)] == position[keys.camera_key(frame)] + 1
        assert position[keys.target_corner_key(0, frame, 3)] == position[keys.camera_key(frame)] - 1
    # The middle frame separates the halves: eliminated after both.
    cameras = [position[keys.camera_key(f)] for f in problem.camera_frames]
    middle = len(cameras) // 2
    assert cameras[middle] > max(cameras[:middle] + cameras[middle + 1:])


def test_ground_landmarks_and_gps_biases_are_eliminated_with_their_frames(rng):
    problem, _, initial = _built(rng, 40, aids=True, target_speed=0.5)
    assert problem.ground and problem.camera_fixes
    elimination = ordering.flight_ordering(problem, initial)
    position = {int(elimination.at(i)): i for i in range(elimination.size())}
    for pairs in problem.ground:
        first = min(pairs.frame_a, pairs.frame_b)
        for key in pairs.landmark_keys():
            # Before the camera of the pair's first frame, after that frame's target corners.
            assert position[key] < position[keys.camera_key(first)]
            assert position[key] > position[keys.target_corner_key(0, first, 3)]
    for fix in problem.camera_fixes:
        assert position[keys.camera_gps_bias_key(fix.bias_index)] == position[keys.target_velocity_key(0, fix.frame)] + 1


@pytest.mark.parametrize("elimination", ["cholesky", "qr"])
def test_recursion_on_a_chain_with_a_shared_variable_matches_the_dense_inverse(rng, elimination):
    """A linear chain of 3- and 6-dimensional variables, all tied to one shared
    variable, with non-unit noise: every block of the dense inverse of the
    information matrix."""
    dims = {key: (3 if key % 2 else 6) for key in range(12)}
    shared = 12
    dims[shared] = 4
    graph = gtsam.GaussianFactorGraph()
    graph.add(0, rng.normal(size=(6, 6)), rng.normal(size=6), gtsam.noiseModel.Diagonal.Sigmas(rng.uniform(0.5, 2, 6)))
    for key in range(12):
        rows = dims[key] + 2
        noise = gtsam.noiseModel.Diagonal.Sigmas(rng.uniform(0.1, 3.0, rows))
        if key + 1 < 12:
            graph.add(key, rng.normal(size=(rows, dims[key])), key + 1, rng.normal(size=(rows, dims[key + 1])),
                      shared, rng.normal(size=(rows, 4)), rng.normal(size=rows), noise)
        else:
            graph.add(key, rng.normal(size=(rows, dims[key])), shared, rng.normal(size=(rows, 4)),
                      rng.normal(size=rows), noise)
    order = gtsam.Ordering(list(range(13)))
    tree = (graph.eliminateMultifrontal(order) if elimination == "cholesky"
            else graph.eliminateMultifrontal(order, gtsam.EliminateQR))
    ours = covariance.bayes_tree_covariances(tree, dims, list(range(13)))
    information, _ = graph.hessian(order)
    dense = np.linalg.inv(information)
    start = np.cumsum([0] + [dims[k] for k in range(13)])
    for key in range(13):
        block = dense[start[key]:start[key + 1], start[key]:start[key + 1]]
        np.testing.assert_allclose(ours[key], block, rtol=1e-8, atol=1e-12 * np.abs(block).max())


def test_singular_system_is_a_runtime_error_as_the_smoother_expects():
    """A point seen in one image only: its depth is free."""
    graph = gtsam.NonlinearFactorGraph()
    calibration = gtsam.Cal3_S2(1000.0, 1000.0, 0.0, 500.0, 500.0)
    pose = gtsam.Pose3()
    graph.add(gtsam.PriorFactorPose3(0, pose, gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    graph.add(gtsam.GenericProjectionFactorCal3_S2(np.array([510.0, 490.0]), gtsam.noiseModel.Isotropic.Sigma(2, 1.0),
                                                   0, 1, calibration))
    values = gtsam.Values()
    values.insert(0, pose)
    values.insert(1, np.array([0.1, -0.1, 10.0]))
    with pytest.raises(RuntimeError):
        covariance.marginal_covariances(graph, values, [0, 1], gtsam.Ordering([1, 0]))
