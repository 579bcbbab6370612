"""A long flight solved in overlapping chunks (skygraph.estimation.chunking) against the same
flight solved whole: the estimates agree to a small fraction of their sigma and the
stds stay honest. Short chunks (tens of frames) keep the tests fast; the flights are
tests/test_smoother.py's (OpenCV's own projection, seeded pixel and survey noise)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from skygraph.estimation.chunking import plan_chunks
from skygraph.estimation.smoother import smooth
from skygraph.estimation.types import CONVERGED, DEGENERATE, SmootherAids, SmootherOptions
from skygraph.frontend.types import CameraModel, MarkerDetection
from tests.test_smoother import CAMERA, _without_target, make_flight

WHOLE = SmootherOptions(pixel_sigma_px=0.3, chunk_frames=None)
CHUNKED = SmootherOptions(pixel_sigma_px=0.3, chunk_frames=40, chunk_overlap_frames=10)
"""90 frames in three chunks: [0, 37) reporting to 27, [27, 64) to 54, [54, 90)."""


def _solve_both(frames, site, camera=CAMERA, **options):
    whole = smooth(frames, site, camera, replace(WHOLE, **options))
    chunked = smooth(frames, site, camera, replace(CHUNKED, **options))
    assert whole.status == CONVERGED, whole.reason
    assert chunked.status == CONVERGED, chunked.reason
    return whole, chunked


def _target_pairs(whole, chunked):
    a, b = whole.target("roller1"), chunked.target("roller1")
    assert a.frames == b.frames
    return list(zip(a.states, b.states))


@pytest.fixture(scope="module")
def surveyed_flight():
    return make_flight(np.random.default_rng(3), 90, pixel_sigma=0.3, survey_sigma=0.05)


@pytest.fixture(scope="module")
def both(surveyed_flight):
    return _solve_both(surveyed_flight.frames, surveyed_flight.site)


def test_chunks_cover_the_flight_once_with_the_overlap_and_bounded_length():
    for n, chunk, overlap in [(90, 40, 10), (91, 40, 10), (100000, 3000, 300), (61, 30, 5), (41, 40, 10)]:
        plan = plan_chunks(n, chunk, overlap)
        assert plan[0].first == 0 and plan[-1].handover == plan[-1].end == n
        assert all(c.end - c.first <= chunk for c in plan)
        for before, after in zip(plan, plan[1:]):
            assert after.first == before.handover  # reported ranges tile the flight
            assert before.end - before.handover == overlap  # the look-ahead
        lengths = [c.end - c.first for c in plan]
        assert max(lengths) - min(lengths) <= overlap + 1  # no short last chunk
    assert plan_chunks(30, 40, 10) == (plan_chunks(30, 40, 10)[0],)


def test_flight_within_one_chunk_is_solved_whole(rng):
    flight = make_flight(rng, 20, pixel_sigma=0.3)
    chunked = smooth(flight.frames, flight.site, CAMERA, replace(CHUNKED, chunk_frames=25))
    whole = smooth(flight.frames, flight.site, CAMERA, WHOLE)
    assert chunked.reason == whole.reason and "chunks" not in chunked.reason
    for a, b in zip(whole.cameras, chunked.cameras):
        np.testing.assert_array_equal(a.site_T_cam, b.site_T_cam)


def test_chunk_length_must_exceed_twice_the_overlap():
    with pytest.raises(ValueError, match="chunk_frames"):
        SmootherOptions(chunk_frames=20, chunk_overlap_frames=10)
    with pytest.raises(ValueError, match="chunk_overlap_frames"):
        SmootherOptions(chunk_overlap_frames=0)


def test_chunked_estimates_agree_with_the_whole_flight_to_a_fraction_of_sigma(both, surveyed_flight):
    whole, chunked = both
    assert "3 chunks" in chunked.reason
    assert chunked.corners == whole.corners and chunked.outlier_corners == whole.outlier_corners == 0
    target = np.array([np.abs(b.site_t_target - a.site_t_target) / a.std_m for a, b in _target_pairs(whole, chunked)])
    assert np.max(target[:, :2]) < 0.25 and np.max(target[:, 2]) < 0.4
    cams_whole, cams_chunked = whole.camera_by_frame(), chunked.camera_by_frame()
    assert set(cams_whole) == set(cams_chunked) == set(range(90))
    camera = np.array([np.abs(cams_chunked[f].site_t_cam - a.site_t_cam) / np.sqrt(np.diag(a.cov_site_t_cam))
                       for f, a in cams_whole.items()])
    assert np.max(camera) < 1.0 and np.median(camera) < 0.2
    assert [f.marker_id for f in whole.features] == [f.marker_id for f in chunked.features]
    for a, b in zip(whole.features, chunked.features):
        assert np.all(np.abs(b.site_t_marker - a.site_t_marker) < 0.4 * a.std_m)
        assert b.frames_seen == a.frames_seen == 90
    # And both are as close to the truth as their stds say (here: the roller in the plane).
    truth = surveyed_flight.target_path
    for result in both:
        normalised = np.concatenate([(s.site_t_target - truth[s.frame])[:2] / s.std_m[:2]
                                     for s in result.target("roller1").states])
        assert np.mean(np.abs(normalised) < 2) > 0.9


def test_chunked_stds_are_honest_never_below_the_whole_flight_ones(both):
    """A chunk does not know what later chunks learn about the markers: its stds may be
    larger (the flight's first frames most), never smaller than the whole flight's
    beyond the linearisation's few per cent; the markers' own, from the last chunk,
    carry every measurement."""
    whole, chunked = both
    target = np.array([b.std_m / a.std_m for a, b in _target_pairs(whole, chunked)])
    assert 0.97 < np.min(target[:, :2]) and np.max(target[:, :2]) < 1.05
    assert 0.97 < np.min(target[:, 2]) and np.max(target[:, 2]) < 1.5 and np.median(target[:, 2]) < 1.1
    cams_chunked = chunked.camera_by_frame()
    camera = np.array([np.sqrt(np.diag(cams_chunked[a.frame].cov_site_t_cam) / np.diag(a.cov_site_t_cam))
                       for a in whole.cameras])
    assert np.min(camera) > 0.93 and np.median(camera) < 1.1 and np.max(camera) < 1.6
    features = np.array([b.std_m / a.std_m for a, b in zip(whole.features, chunked.features)])
    assert 0.92 < np.min(features) and np.max(features) < 1.05


def test_target_dropout_across_a_handover_is_bridged_by_the_motion_model(rng):
    """The roller is unseen in frames 45-60, across the hand-over at frame 54: the
    next chunk starts from the previous one's marginal of its pose and twist, so the
    gap is bridged as the whole flight bridges it, std growing into the gap."""
    flight = make_flight(rng, 90, pixel_sigma=0.3)
    frames = _without_target(flight.frames, 45, 60)
    whole, chunked = _solve_both(frames, flight.site)
    pairs = _target_pairs(whole, chunked)
    assert [b.observed for _, b in pairs] == [not 45 <= f <= 60 for f in range(90)]
    horizontal = np.array([np.hypot(*b.std_m[:2]) for _, b in pairs])
    assert np.all(np.diff(horizontal[44:53]) > 0)
    assert horizontal[53] > 3 * np.median(horizontal[:40])
    ratio = horizontal / np.array([np.hypot(*a.std_m[:2]) for a, _ in pairs])
    assert np.all((0.97 < ratio) & (ratio < 1.1)) and np.all(np.abs(ratio[45:61] - 1) < 0.05), ratio.round(3)
    offsets = np.array([np.linalg.norm((b.site_t_target - a.site_t_target)[:2]) / np.hypot(*a.std_m[:2])
                        for a, b in pairs])
    assert np.max(offsets) < 0.4 and np.max(offsets[45:61]) < 0.15, offsets.round(3)


def test_feature_marker_seen_only_in_the_first_chunk_is_carried_to_the_end(rng):
    flight = make_flight(rng, 90, pixel_sigma=0.3, survey_sigma=0.05)
    frames = tuple(replace(f, markers=tuple(m for m in f.markers if not (m.marker_id == 10 and f.frame >= 25)))
                   for f in flight.frames)
    whole, chunked = _solve_both(frames, flight.site)
    early = {f.marker_id: f for f in chunked.features}[10]
    reference = {f.marker_id: f for f in whole.features}[10]
    assert early.frames_seen == reference.frames_seen == 25
    assert np.all(np.abs(early.site_t_marker - reference.site_t_marker) < 0.3 * reference.std_m)
    assert np.all(np.abs(early.std_m / reference.std_m - 1) < 0.05)


@pytest.mark.slow
def test_misread_in_a_later_chunk_is_gated_as_in_the_whole_flight(rng):
    """Feature marker 12's id on the roller's corners in frame 70 (the last chunk)."""
    flight = make_flight(rng, 90, pixel_sigma=0.3)
    frames = list(flight.frames)
    misread = frames[70].by_id()[100]
    frames[70] = replace(frames[70], markers=tuple(
        m for m in frames[70].markers if m.marker_id not in (12, 100)) + (MarkerDetection(12, misread.corners_px),))
    whole, chunked = _solve_both(frames, flight.site)
    assert chunked.rejected_detections == whole.rejected_detections == ((70, 12),)
    state = {s.frame: s for s in chunked.target("roller1").states}
    assert np.linalg.norm(state[75].site_t_target - flight.target_path[75]) < 0.03


def test_refined_intrinsics_are_carried_across_chunks(rng):
    """k1 off by 0.03: the calibration is a flight-wide variable, carried like the
    markers; the last chunk's refinement matches the whole flight's."""
    flight = make_flight(rng, 90, pixel_sigma=0.3)
    dist = CAMERA.dist_coeffs.copy()
    dist[0] += 0.03
    wrong = CameraModel(CAMERA.width_px, CAMERA.height_px, CAMERA.camera_matrix, dist)
    whole, chunked = _solve_both(flight.frames, flight.site, wrong, refine_intrinsics=True)
    assert abs(chunked.intrinsics[5] - CAMERA.dist_coeffs[0]) < 0.005
    assert abs(chunked.intrinsics[5] - whole.intrinsics[5]) < 0.002
    # fx fy skew cx cy: within a pixel of each other (their prior's sigma: 20 px).
    np.testing.assert_allclose(chunked.intrinsics[:5], whole.intrinsics[:5], atol=1.0)


@pytest.mark.slow
def test_aids_across_a_handover_homographies_and_drone_gps(rng):
    """Frames 45-60 (across the hand-over at 54; the chunk before it solves to 63)
    show two feature markers and the roller; homographies between consecutive frames and the drone's GPS (2 m
    offset, 0.5 m white) go into each chunk as into the whole flight. The drone-GPS
    bias is learnt per chunk (information lost: the stds may grow, never shrink)."""
    from tests.test_graph_aids import _drone_fixes, _keep_features, ground_observation

    flight = make_flight(rng, 90, pixel_sigma=0.3)
    frames = _keep_features(flight.frames, 45, 60, keep=(10, 11))
    homographies = [ground_observation(rng, flight, i, i + 1, n=10) for i in range(40, 70)]
    fixes = _drone_fixes(rng, flight, np.array([2.0, -1.0, 5.0]), np.array([0.5, 0.5, 1.0]))
    aids = SmootherAids(homographies=homographies, camera_gps=fixes)
    options = dict(ground_pixel_sigma_px=0.5)
    whole = smooth(frames, flight.site, CAMERA, replace(WHOLE, **options), aids=aids)
    chunked = smooth(frames, flight.site, CAMERA, replace(CHUNKED, **options), aids=aids)
    assert whole.status == chunked.status == CONVERGED, chunked.reason
    assert chunked.ground_pairs == whole.ground_pairs == 30 * 10
    pairs = _target_pairs(whole, chunked)
    ratio = np.array([b.std_m[:2] / a.std_m[:2] for a, b in pairs])
    assert np.min(ratio) > 0.97 and np.median(ratio) < 1.1
    offsets = np.array([np.abs(b.site_t_target - a.site_t_target)[:2] / a.std_m[:2] for a, b in pairs])
    # Most apart just before the hand-over in the stretch: the chunk's look-ahead
    # sees only three frames after it (an overlap shorter than a stretch with few
    # markers leaves the frames before the hand-over without the whole flight's anchor).
    assert np.max(offsets) < 0.5 and np.median(offsets) < 0.1
    errors = np.array([np.linalg.norm((b.site_t_target - flight.target_path[b.frame])[:2]) for _, b in pairs])
    assert np.max(errors) < 0.03


def test_chunk_without_feature_markers_makes_the_flight_degenerate_and_hands_on_the_past(rng):
    """No feature marker in frames 20-70: the middle chunk [27, 64) has nothing to tie
    its cameras to the site. The flight is DEGENERATE and says why; the chunks around
    it are still solved, the last one from what the first one knew (feature marker 12
    is not seen after frame 20)."""
    flight = make_flight(rng, 90, pixel_sigma=0.3)
    frames = tuple(replace(f, markers=tuple(m for m in f.markers if m.marker_id == 100 or not 20 <= f.frame <= 70))
                   for f in flight.frames)
    result = smooth(frames, flight.site, CAMERA, CHUNKED)
    assert result.status == DEGENERATE and "frames 27-63: no feature marker seen" in result.reason
    # The roller's marker alone keeps a camera in frames 20-26 and 54-70, bridged by
    # the camera walk from the chunks' markers (as the whole flight would).
    assert set(result.camera_by_frame()) == set(range(27)) | set(range(54, 90))
    state = {s.frame: s for s in result.target("roller1").states}
    assert np.linalg.norm(state[80].site_t_target - flight.target_path[80]) < 0.03
    features = {f.marker_id: f for f in result.features}
    assert set(features) == {m.marker_id for m in flight.site.feature_markers}
    assert np.linalg.norm(features[12].site_t_marker - flight.true_markers[12][:3, 3]) < 3 * np.max(features[12].std_m)


@pytest.mark.slow
def test_reports_in_forked_children_equal_the_inline_ones_to_the_bit(surveyed_flight):
    """The hand-over marginals and the chunk reports run in forked children beside the
    next chunk's solve, or inline: the same functions on the same graphs."""
    forked = smooth(surveyed_flight.frames, surveyed_flight.site, CAMERA, CHUNKED, parallel=True)
    inline = smooth(surveyed_flight.frames, surveyed_flight.site, CAMERA, CHUNKED, parallel=False)
    assert forked.status == inline.status == CONVERGED and forked.reason == inline.reason
    assert forked.iterations == inline.iterations and forked.final_error == inline.final_error
    for a, b in zip(forked.cameras, inline.cameras, strict=True):
        assert a.frame == b.frame and a.reprojection_rms_px == b.reprojection_rms_px
        np.testing.assert_array_equal(a.site_T_cam, b.site_T_cam)
        np.testing.assert_array_equal(a.covariance, b.covariance)
    for a, b in zip(forked.target("roller1").states, inline.target("roller1").states, strict=True):
        np.testing.assert_array_equal(a.site_t_target, b.site_t_target)
        np.testing.assert_array_equal(a.cov_site_t_target, b.cov_site_t_target)
    for a, b in zip(forked.features, inline.features, strict=True):
        np.testing.assert_array_equal(a.cov_site_t_marker, b.cov_site_t_marker)


@pytest.mark.parametrize("refine", [False, True])
def test_next_chunk_is_built_for_the_keys_the_marginal_turns_out_to_hold(surveyed_flight, refine):
    """The next chunk is built while the hand-over marginal is computed, for the keys
    handover.expected_carry predicts; a wrong prediction would cost a second build. Checked
    on each hand-over of a flight, the calibration refined or not, and with the
    roller unseen across the second hand-over."""
    from skygraph.estimation import chunking, handover

    options = replace(CHUNKED, refine_intrinsics=refine)
    frames = _without_target(surveyed_flight.frames, 45, 60)
    plan = plan_chunks(len(frames), options.chunk_frames, options.chunk_overlap_frames)
    spans = chunking._target_spans(frames, surveyed_flight.site, {})
    carry = None
    for chunk in plan[:-1]:
        part = list(frames[chunk.first:chunk.end])
        given = dict(carry.cameras) if carry is not None else {}
        solved = chunking._solve_chunk(part, surveyed_flight.site, CAMERA, options, given, carry, spans,
                                       SmootherAids())
        handover_frame = frames[chunk.handover].frame
        expected = handover.expected_carry(solved, handover_frame, carry)
        marginal = handover.past_marginal(solved, handover_frame, carry)
        assert frozenset(marginal.order) == expected.prior_keys
        carry = handover.with_marginal(expected, marginal, solved.values)
        assert carry.prior is not None and carry.linearization is expected.linearization


@pytest.mark.slow
def test_a_worker_killed_midway_leaves_its_work_to_the_parent(surveyed_flight, monkeypatch):
    """A forked worker that dies without a word (killed, out of memory) after sending
    the hand-over marginal: the parent reports that chunk itself, the same answer."""
    import os

    from skygraph.estimation import chunking

    parent = os.getpid()
    report = chunking._report_chunk

    def dying_in_children(*args, **kwargs):
        if os.getpid() != parent:
            os._exit(9)
        return report(*args, **kwargs)

    monkeypatch.setattr(chunking, "_report_chunk", dying_in_children)
    survived = smooth(surveyed_flight.frames, surveyed_flight.site, CAMERA, CHUNKED, parallel=True)
    monkeypatch.setattr(chunking, "_report_chunk", report)
    inline = smooth(surveyed_flight.frames, surveyed_flight.site, CAMERA, CHUNKED, parallel=False)
    assert survived.status == inline.status == CONVERGED
    for a, b in zip(survived.cameras, inline.cameras, strict=True):
        np.testing.assert_array_equal(a.covariance, b.covariance)


def _fork_allowed(queue) -> None:
    from skygraph.estimation.chunking import _parallel_reports

    queue.put(_parallel_reports(None))


@pytest.mark.slow
def test_a_daemonic_process_reports_inline_as_it_may_not_fork():
    """Dask runs tasks in daemonic worker processes, which may not start children."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    child = context.Process(target=_fork_allowed, args=(queue,), daemon=True)
    child.start()
    assert queue.get(timeout=60) is False
    child.join()
