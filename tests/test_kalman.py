"""The Kalman filter and RTS smoother on per-frame target positions (skygraph.estimation.kalman).

Synthetic tracks at 25 Hz: a roller going back and forth at 2 m/s with smooth
(cosine) turnarounds, measured with 2 cm white noise and random dropouts; and,
where the filter's statistics are pinned, a track drawn from the filter's own
white-noise-acceleration model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from skygraph.estimation.kalman import (
    LOST,
    PREDICTED,
    REJECTED,
    UPDATED,
    FilterOptions,
    KindMotion,
    SurveyMisfit,
    SurveyTerms,
    filter_track,
    pnp_white_std,
    rts_smooth,
)

RATE_HZ = 25.0
NOISE_M = 0.02


def back_and_forth(n: int, speed_mps=2.0, leg_s=8.0, turn_s=3.0, heading_rad=math.radians(30)):
    """(t_s, truth_xy): legs at constant speed joined by cosine speed profiles
    (peak deceleration pi * speed / turn_s, 2.1 m/s^2 here), along one heading."""
    t = np.arange(n) / RATE_HZ
    phase = t % (2 * (leg_s + turn_s))
    cos_turn = lambda p: np.cos(np.pi * np.clip(p, 0, turn_s) / turn_s)  # noqa: E731
    v = np.where(phase < leg_s, speed_mps,
        np.where(phase < leg_s + turn_s, speed_mps * cos_turn(phase - leg_s),
        np.where(phase < 2 * leg_s + turn_s, -speed_mps, -speed_mps * cos_turn(phase - 2 * leg_s - turn_s))))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) / RATE_HZ)])
    direction = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    return t, np.array([12.0, 30.0]) + s[:, None] * direction


def wnoa_track(n: int, psd_m2_s3: float, rng):
    """(t_s, truth_xy) drawn exactly from the constant-velocity model with white
    acceleration of PSD psd_m2_s3 (the filter's own model)."""
    dt = 1 / RATE_HZ
    Q = psd_m2_s3 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    L = np.linalg.cholesky(Q)
    state = np.zeros((n, 2, 2))  # frame, axis, (position, velocity)
    state[0, :, 1] = [1.0, -0.5]
    for k in range(1, n):
        for axis in range(2):
            p, v = state[k - 1, axis]
            state[k, axis] = [p + dt * v, v] + L @ rng.standard_normal(2)
    return np.arange(n) / RATE_HZ, state[:, :, 0]


def measure(truth_xy, rng, dropout=0.1):
    measured = truth_xy + rng.normal(0, NOISE_M, truth_xy.shape)
    measured[rng.random(len(truth_xy)) < dropout] = np.nan
    ends = [0, len(truth_xy) - 1]  # the track spans all frames
    measured[ends] = truth_xy[ends] + rng.normal(0, NOISE_M, (2, 2))
    return measured


def run(t, measured, options=FilterOptions(), kind="roller", **kwargs):
    return filter_track(t, np.arange(len(t)), measured, np.full(len(t), NOISE_M), options, kind, **kwargs)


def rms(errors):
    return float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))


def containment(result, truth_xy):
    """Share of rows whose error lies within the reported 1-sigma, per axis."""
    errors = result.site_t_target[:, :2] - truth_xy[result.frame]
    return np.mean(np.abs(errors) < result.std_m[:, :2], axis=0)


@pytest.fixture
def roller(rng):
    t, truth = back_and_forth(1500)
    measured = measure(truth, rng)
    return t, truth, measured


def test_filter_beats_raw_measurements_and_rts_beats_filter(roller):
    t, truth, measured = roller
    filtered = run(t, measured)
    smoothed = rts_smooth(filtered)
    seen = ~np.isnan(measured[:, 0])
    raw_rms = rms(measured[seen] - truth[seen])
    filter_rms = rms(filtered.site_t_target[:, :2] - truth)
    rts_rms = rms(smoothed.site_t_target[:, :2] - truth)
    assert filtered.counts[LOST] == 0 and len(filtered.frame) == len(t)
    assert filter_rms < 0.85 * raw_rms  # measured: 0.028 raw, 0.020 filter, 0.011 RTS
    assert rts_rms < 0.7 * filter_rms
    # including the frames without a measurement, which raw PnP cannot give at all
    assert filtered.counts[PREDICTED] == np.count_nonzero(~seen)


def test_ten_frame_dropout_is_bridged_with_std_growing_through_the_gap(roller):
    t, truth, measured = roller
    gap = np.arange(400, 410)  # on a constant-speed leg (t = 16 s)
    measured = measured.copy()
    measured[gap] = np.nan
    measured[gap[0] - 1] = truth[gap[0] - 1]
    measured[gap[-1] + 1] = truth[gap[-1] + 1]
    filtered = run(t, measured)
    smoothed = rts_smooth(filtered)

    assert all(filtered.status[i] == PREDICTED for i in gap)
    std = filtered.std_m[:, 0]
    assert np.all(np.diff(std[gap[0] - 1 : gap[-1] + 1]) > 0)
    assert std[gap[-1] + 1] < std[gap[-1]] and std[gap[-1] + 1] < std[gap[0]]
    errors = np.abs(filtered.site_t_target[gap, :2] - truth[gap])
    assert np.all(errors < 3 * filtered.std_m[gap, :2])
    # the smoother sees both sides: smaller std, largest in the middle of the gap
    rts_std = smoothed.std_m[gap, 0]
    assert np.all(rts_std < std[gap])
    assert np.argmax(rts_std) in (4, 5)


def test_outlier_a_metre_off_is_gated_out_and_counted_and_leaves_the_estimate_unchanged(roller):
    t, truth, measured = roller
    k = 150  # on a leg, t = 6 s
    clean = measured.copy()
    clean[k] = truth[k]
    with_outlier = clean.copy()
    with_outlier[k] = truth[k] + [1.0, 0.0]
    without = clean.copy()
    without[k] = np.nan

    baseline = run(t, clean)
    gated = run(t, with_outlier)
    skipped = run(t, without)
    assert baseline.status[k] == UPDATED
    assert gated.status[k] == REJECTED
    assert gated.counts[REJECTED] == skipped.counts[REJECTED] + 1
    assert gated.nis[k] > 10 * gated.gate_nis
    np.testing.assert_array_equal(gated.site_t_target, skipped.site_t_target)
    np.testing.assert_array_equal(gated.cov_site_t_target, skipped.cov_site_t_target)
    assert np.all(np.abs(gated.site_t_target[k, :2] - truth[k]) < 3 * gated.std_m[k, :2])


def test_nis_and_rejection_rate_are_chi_square_on_the_filters_own_model(rng):
    psd = FilterOptions().motion_for("roller").accel_psd_m2_s3
    t, truth = wnoa_track(3000, psd, rng)
    filtered = run(t, measure(truth, rng))
    nis = filtered.nis[np.isfinite(filtered.nis)]
    # chi-square, 2 dof: mean 2, std of the mean over ~2700 innovations 0.04
    assert 1.85 < nis.mean() < 2.15
    assert 0.003 < np.mean(nis > filtered.gate_nis) < 0.02  # 1 % expected at the 99 % gate
    assert filtered.counts[REJECTED] == np.count_nonzero(nis > filtered.gate_nis)


def test_one_sigma_containment_is_gaussian_on_the_filters_own_model(rng):
    psd = FilterOptions().motion_for("roller").accel_psd_m2_s3
    t, truth = wnoa_track(3000, psd, rng)
    filtered = run(t, measure(truth, rng))
    for result in (filtered, rts_smooth(filtered)):
        share = containment(result, truth)
        assert np.all((share > 0.62) & (share < 0.75)), share


def test_one_sigma_containment_on_the_back_and_forth_roller(rng):
    # Smoothed errors stay correlated for seconds, so one minute of track is only a
    # few dozen independent samples: pool six noise draws of the same path.
    t, truth = back_and_forth(1500)
    filter_share, rts_share = [], []
    for _ in range(6):
        filtered = run(t, measure(truth, rng))
        filter_share.append(containment(filtered, truth))
        rts_share.append(containment(rts_smooth(filtered), truth))
    filter_share, rts_share = np.mean(filter_share, axis=0), np.mean(rts_share, axis=0)
    # measured: 0.72 filter, 0.74 RTS per axis. Above 0.683 because the path has no
    # acceleration on its legs, where the model allows 0.7 m/s^2 all the time: the
    # std errs on the safe side, the smoother's a little more.
    assert np.all((filter_share > 0.62) & (filter_share < 0.76)), filter_share
    assert np.all((rts_share > 0.62) & (rts_share < 0.78)), rts_share


def test_coast_limit_stops_estimates_after_a_long_gap_and_a_new_segment_starts(roller):
    t, truth, measured = roller
    measured = measured.copy()
    gap = np.arange(300, 360)  # 2.4 s without the marker
    measured[gap] = np.nan
    measured[[gap[0] - 1, gap[-1] + 1]] = truth[[gap[0] - 1, gap[-1] + 1]]
    options = FilterOptions(max_coast_s=1.0)
    filtered = run(t, measured, options)

    since = t[gap] - t[gap[0] - 1]
    status = np.array(filtered.status)
    assert np.all(status[gap][since <= 1.0 + 1e-9] == PREDICTED)
    assert np.all(status[gap][since > 1.0 + 1e-9] == LOST)
    assert np.all(np.isnan(filtered.site_t_target[gap][since > 1.0 + 1e-9]))
    assert not np.any(filtered.estimated[gap][since > 1.0 + 1e-9])
    assert filtered.counts[LOST] == np.count_nonzero(since > 1.0 + 1e-9)
    assert filtered.counts["segments"] == 2
    assert status[gap[-1] + 1] == UPDATED and filtered.segment[gap[-1] + 1] == 1

    # each segment is smoothed on its own: the second equals a run started after the gap
    after = slice(gap[-1] + 1, None)
    alone = rts_smooth(filter_track(t[after], np.arange(len(t))[after], measured[after],
                                    np.full(len(t) - gap[-1] - 1, NOISE_M), options, "roller"))
    np.testing.assert_allclose(rts_smooth(filtered).site_t_target[after], alone.site_t_target, atol=1e-12)


def test_track_restarts_after_consecutive_rejections_instead_of_drifting(roller, rng):
    t, truth, measured = roller
    jumped = measured.copy()
    jumped[500:510] = truth[500:510] + rng.normal(0, NOISE_M, (10, 2))
    jumped[500:] += [0.5, 0.0]  # e.g. the marker was moved on the machine
    filtered = run(t, jumped)
    assert filtered.status[500:505] == (REJECTED,) * 5
    assert filtered.status[505] == UPDATED and filtered.segment[505] == 1
    later = slice(600, None)
    assert rms(filtered.site_t_target[later, :2] - (truth[later] + [0.5, 0.0])) < 0.03


def test_z_is_carried_through_from_the_marker_plane(roller):
    t, truth, measured = roller
    xyz = np.column_stack([measured, np.where(np.isnan(measured[:, 0]), np.nan, 0.85)])
    std = np.column_stack([np.full(len(t), NOISE_M), np.full(len(t), NOISE_M), np.full(len(t), 0.01)])
    filtered = filter_track(t, np.arange(len(t)), xyz, std, FilterOptions(), "roller")
    for result in (filtered, rts_smooth(filtered)):
        np.testing.assert_allclose(result.site_t_target[:, 2], 0.85)
        np.testing.assert_allclose(result.std_m[:, 2], 0.01)
        np.testing.assert_array_equal(result.cov_site_t_target[:, 2, :2], 0.0)
    np.testing.assert_array_equal(filtered.site_t_target[:, :2], run(t, measured).site_t_target[:, :2])
    assert np.all(np.isnan(run(t, measured).site_t_target[:, 2]))


def test_rows_span_first_to_last_measurement_and_no_measurement_gives_no_rows():
    t = np.arange(10) / RATE_HZ
    measured = np.full((10, 2), np.nan)
    empty = filter_track(t, np.arange(10), measured, np.full(10, NOISE_M), FilterOptions(), "paver")
    assert len(empty.frame) == 0 and empty.counts == {UPDATED: 0, PREDICTED: 0, REJECTED: 0, LOST: 0, "segments": 0,
                                                     "misfits": 0}
    assert len(rts_smooth(empty).frame) == 0
    measured[[3, 6]] = [[1.0, 2.0], [1.1, 2.0]]
    result = filter_track(t, np.arange(10) + 100, measured, np.full(10, NOISE_M), FilterOptions(), "paver")
    np.testing.assert_array_equal(result.frame, [103, 104, 105, 106])
    assert result.status == (UPDATED, PREDICTED, PREDICTED, UPDATED)


def test_pnp_white_std_scales_with_rms_and_gsd_with_a_floor_and_a_fallback():
    options = FilterOptions(measurement_floor_m=0.003, rms_sigma_scale=1.0, fallback_sigma_m=0.03)
    white = pnp_white_std([2.0, 0.1, np.nan], 0.01, options)
    np.testing.assert_allclose(white, [0.02, 0.003, 0.03])  # 2 px x 1 cm/px; the floor; unknown RMS
    with pytest.raises(ValueError):
        pnp_white_std(1.0, 0.0)


def test_kind_sets_the_process_noise():
    options = FilterOptions(motion=(("paver", KindMotion(max_speed_mps=0.5, accel_sigma_mps2=0.1)),))
    assert options.motion_for("paver").accel_psd_m2_s3 == pytest.approx(0.01)
    assert options.motion_for("roller") == FilterOptions().motion_for("roller")
    assert FilterOptions().gate_nis == pytest.approx(9.2103, abs=1e-4)
    t = np.arange(50) / RATE_HZ
    measured = np.column_stack([t, 0 * t])
    measured[20:30] = np.nan
    std = np.full(50, NOISE_M)
    paver = filter_track(t, np.arange(50), measured, std, FilterOptions(), "paver")
    vehicle = filter_track(t, np.arange(50), measured, std, FilterOptions(), "vehicle")
    assert paver.std_m[29, 0] < vehicle.std_m[29, 0]


def _valid(n=5):
    t = np.arange(n) / RATE_HZ
    return t, np.arange(n), np.column_stack([t, t]), np.full(n, NOISE_M)


@pytest.mark.parametrize(
    "change",
    [
        lambda t, f, z, s: (t[::-1], f, z, s),  # unsorted times
        lambda t, f, z, s: (np.r_[t[:2], t[1:4]], f, z, s),  # a repeated time
        lambda t, f, z, s: (t[:4], f, z, s),  # lengths differ
        lambda t, f, z, s: (t, f, z[:4], s),
        lambda t, f, z, s: (t, f, z, s[:3]),
        lambda t, f, z, s: (t, f.astype(float), z, s),  # frame indices must be integers
        lambda t, f, z, s: (t, f, np.where([[0, 0], [1, 0], [0, 0], [0, 0], [0, 0]], np.nan, z), s),  # half a row
        lambda t, f, z, s: (t, f, z, np.r_[s[:4], 0.0]),  # zero std
        lambda t, f, z, s: (t, f, np.column_stack([z, t]), s),  # x, y, z without a z std
        lambda t, f, z, s: (t, f, z[:, :1], s),
    ],
)
def test_malformed_input_raises_value_error(change):
    t, f, z, s = change(*_valid())
    with pytest.raises(ValueError):
        filter_track(t, f, z, s, FilterOptions(), "roller")


def test_bad_kind_and_options_raise_value_error():
    with pytest.raises(ValueError):
        filter_track(*_valid(), FilterOptions(), "tractor")
    for bad in ({"gate_probability": 0.0}, {"max_coast_s": 0.0}, {"measurement_floor_m": -1.0},
                {"max_rejections_in_row": 0}, {"motion": (("tractor", KindMotion(1.0, 1.0)),)}):
        with pytest.raises(ValueError):
            FilterOptions(**bad)
    with pytest.raises(ValueError):
        rts_smooth(rts_smooth(filter_track(*_valid(), FilterOptions(), "roller")))


def test_white_noise_is_read_from_the_tracks_own_scatter_not_its_bias():
    from skygraph.estimation.kalman import white_noise_from_track

    rng = np.random.default_rng(7)
    frames = np.arange(500)
    t = frames / 25.0
    path = np.column_stack([2.0 * np.sin(0.2 * t), 1.5 * t])  # smooth motion, about 2 m/s
    measured = path + np.array([0.04, -0.03]) + rng.normal(0, 0.003, (500, 2))  # 4 cm bias, 3 mm white
    assert white_noise_from_track(frames, measured) == pytest.approx(0.003, rel=0.15)
    # Gaps break the runs of consecutive frames; too few left gives no answer.
    assert white_noise_from_track(frames[::2], measured[::2]) is None


# ---------------------------------------------------------------------------
# survey errors as states


def survey_terms(sigma_m, jacobian_xy):
    """SurveyTerms for markers 0..M-1, from per-frame (n, 2, 2M) x/y sensitivities
    (the markers' z columns left at zero)."""
    n, _, cols = jacobian_xy.shape
    jacobian = np.zeros((n, 2, 3 * (cols // 2)))
    for k in range(cols // 2):
        jacobian[:, :, 3 * k:3 * k + 2] = jacobian_xy[:, :, 2 * k:2 * k + 2]
    return SurveyTerms(tuple(range(cols // 2)), np.broadcast_to(sigma_m, (cols // 2,)), jacobian)


def through(markers_per_frame, n_markers):
    """(n, 2, 2M) x/y sensitivities of a position measured as the mean of the given
    markers' survey errors (what PnP on the markers' centres does near the nadir)."""
    jacobian = np.zeros((len(markers_per_frame), 2, 2 * n_markers))
    for row, used in enumerate(markers_per_frame):
        for k in used:
            jacobian[row, :, 2 * k:2 * k + 2] = np.eye(2) / len(used)
    return jacobian


def test_sigma_through_one_marker_is_pixel_noise_and_marker_sigma_in_quadrature(rng):
    """A parked paver seen through one marker: one frame states sqrt(white^2 + sigma^2);
    the frames after it average the white part down, never the marker's."""
    n, white_m, sigma_m = 1000, 0.01, 0.05
    t = np.arange(n) / RATE_HZ
    offset = rng.normal(0, sigma_m, 2)
    measured = np.array([3.0, 4.0]) + offset + rng.normal(0, white_m, (n, 2))
    survey = survey_terms(sigma_m, through([[0]] * n, 1))
    result = filter_track(t, np.arange(n), measured, np.full(n, white_m), FilterOptions(), "paver", survey=survey)
    assert result.std_m[0, :2] == pytest.approx([math.hypot(white_m, sigma_m)] * 2, rel=1e-9)
    # The marker's error and the paver's position are one sum: the filter cannot
    # split it, and says so by leaving the survey's sigma where it was ...
    np.testing.assert_allclose(result.survey_std_m[-1, 0, :2], sigma_m, rtol=1e-6)
    # ... so it is the plain filter on the sum, with the marker's variance added in full.
    plain = filter_track(t, np.arange(n), measured, np.full(n, white_m), FilterOptions(), "paver")
    np.testing.assert_allclose(result.site_t_target[:, :2], plain.site_t_target[:, :2], atol=1e-9)
    np.testing.assert_allclose(result.std_m[:, :2] ** 2, plain.std_m[:, :2] ** 2 + sigma_m**2, rtol=1e-9)
    assert np.all(plain.std_m[-1, :2] < 0.7 * white_m)  # the paver's motion model limits the averaging


def test_a_change_of_marker_learns_the_difference_of_their_survey_errors():
    """Through marker A, then through marker B (survey errors known to the test): at
    the switch the filter learns delta_B - delta_A, its target estimate moves to the
    average of the two, and the RTS pass carries that back to the frames through A."""
    n, white_m, sigma_m = 200, 0.003, 0.05
    delta = np.array([[0.04, 0.0], [-0.04, 0.02]])  # A, B: surveyed minus true, metres
    t, truth = back_and_forth(n, speed_mps=0.8)  # a paver laying, on a straight leg at the switch
    used = [[0]] * 100 + [[1]] * 100
    jacobian = through(used, 2)
    noise = np.random.default_rng(5).normal(0, white_m, (n, 2))
    measured = truth + np.einsum("nij,j->ni", jacobian, delta.ravel()) + noise
    survey = survey_terms(sigma_m, jacobian)
    result = filter_track(t, np.arange(n), measured, np.full(n, white_m), FilterOptions(), "paver", survey=survey)
    smoothed = rts_smooth(result)

    assert result.counts[REJECTED] <= 2  # the 9 cm jump is a survey difference the filter expects
    # Learnt at the switch, as well as the motion model predicts across it (~4 mm).
    learnt = result.survey_error_m[-1, 1, :2] - result.survey_error_m[-1, 0, :2]
    P = result.state_cov[-1]
    learnt_std = np.sqrt([P[7, 7] + P[4, 4] - 2 * P[4, 7], P[8, 8] + P[5, 5] - 2 * P[5, 8]])
    assert np.all(learnt_std < 0.01)
    assert np.all(np.abs(learnt - (delta[1] - delta[0])) < 3 * learnt_std)
    # With equal priors the best split is the average: the error is the mean offset.
    mean_offset = delta.mean(axis=0)
    np.testing.assert_allclose(result.site_t_target[-1, :2] - truth[-1], mean_offset, atol=0.006)
    np.testing.assert_allclose(smoothed.site_t_target[:100, :2] - truth[:100], np.broadcast_to(mean_offset, (100, 2)),
                               atol=0.008)
    # ... and its sigma, sigma / sqrt(2) once the difference is known, says so.
    assert result.std_m[-1, 0] == pytest.approx(sigma_m / math.sqrt(2), rel=0.05)
    assert np.all(result.std_m[:100, 0] > 0.9 * sigma_m)


@pytest.mark.slow
def test_a_changing_marker_set_beats_pnp_and_the_stated_sigma_is_honest(rng):
    """A roller seen through a window of 4 of 12 markers that slides on every 40
    frames: PnP's error is the mean survey error of the window, the filter's is smaller
    and its 1-sigma holds about 68 % of the errors, over 20 drawn surveys."""
    n, markers, white_m, sigma_m = 480, 12, 0.004, 0.05
    t, truth = back_and_forth(n)
    used = [list(range(k // 40, k // 40 + 4)) for k in range(n)]
    used = [[m % markers for m in window] for window in used]
    jacobian = through(used, markers)
    survey = survey_terms(sigma_m, jacobian)
    pnp_errors, filter_errors, rts_errors, within, rts_within = [], [], [], [], []
    for _ in range(20):
        delta = rng.normal(0, sigma_m, 2 * markers)
        error = np.einsum("nij,j->ni", jacobian, delta) + rng.normal(0, white_m, (n, 2))
        result = filter_track(t, np.arange(n), truth + error, np.full(n, white_m), FilterOptions(), "roller",
                              survey=survey)
        smoothed = rts_smooth(result)
        pnp_errors.append(error)
        filter_errors.append(result.site_t_target[:, :2] - truth)
        rts_errors.append(smoothed.site_t_target[:, :2] - truth)
        within.append(np.abs(filter_errors[-1]) <= result.std_m[:, :2])
        rts_within.append(np.abs(rts_errors[-1]) <= smoothed.std_m[:, :2])
    pnp_rms, filter_rms, rts_rms = (rms(np.concatenate(e)) for e in (pnp_errors, filter_errors, rts_errors))
    assert filter_rms < 0.9 * pnp_rms and rts_rms < 0.7 * pnp_rms  # measured: 3.6, 2.8, 2.2 cm (RMS)
    # measured: 0.68 filter, 0.66 RTS
    assert 0.60 < np.mean(within) < 0.76 and 0.60 < np.mean(rts_within) < 0.76


def test_a_metre_outlier_is_gated_out_with_survey_states_too(rng):
    n = 200
    t, truth = back_and_forth(n)
    jacobian = through([[0, 1, 2, 3]] * n, 4)
    survey = survey_terms(0.05, jacobian)
    measured = truth + rng.normal(0, 0.005, (n, 2))
    measured[120] += [1.0, 0.0]
    result = filter_track(t, np.arange(n), measured, np.full(n, 0.005), FilterOptions(), "roller", survey=survey)
    assert result.status[120] == REJECTED and result.counts[REJECTED] <= 3
    assert np.hypot(*(result.site_t_target[120, :2] - truth[120])) < 0.05


def test_the_rts_pass_is_filterpys_rts_smoother_on_the_whole_state(rng):
    n = 120
    t, truth = back_and_forth(n)
    jacobian = through([[0, 1]] * 60 + [[1, 2]] * 60, 3)
    survey = survey_terms(0.05, jacobian)
    measured = truth + rng.normal(0, 0.01, (n, 2))
    result = filter_track(t, np.arange(n), measured, np.full(n, 0.01), FilterOptions(), "roller", survey=survey)
    dim = result.state.shape[1]
    Fs, Qs = np.tile(np.eye(dim), (n, 1, 1)), np.zeros((n, dim, dim))
    Fs[:, :4, :4], Qs[:, :4, :4] = result.transition, result.process_cov
    xs, ps, _, _ = KalmanFilter(dim_x=dim, dim_z=2).rts_smoother(np.array(result.state), np.array(result.state_cov),
                                                                  Fs=list(Fs), Qs=list(Qs))
    smoothed = rts_smooth(result)
    np.testing.assert_allclose(smoothed.state, xs, atol=1e-9)
    np.testing.assert_allclose(smoothed.state_cov, ps, atol=1e-12)


def test_a_new_segment_keeps_what_was_learnt_of_the_survey():
    n, white_m = 200, 0.003
    t, truth = back_and_forth(n)
    jacobian = through([[0]] * 60 + [[1]] * 40 + [[0]] * 100, 2)
    delta = np.array([0.04, 0.0, -0.04, 0.02])
    measured = truth + np.einsum("nij,j->ni", jacobian, delta) + np.random.default_rng(2).normal(0, white_m, (n, 2))
    measured[100:140] = np.nan  # 1.6 s unseen: the motion state is lost
    result = filter_track(t, np.arange(n), measured, np.full(n, white_m), FilterOptions(), "roller",
                          survey=survey_terms(0.05, jacobian))
    assert result.counts["segments"] == 2 and result.segment[140] == 1
    # back through marker A: still corrected by half the difference learnt through B
    np.testing.assert_allclose(result.site_t_target[140, :2] - truth[140], [0.0, 0.01], atol=0.008)


@pytest.mark.parametrize("bad", [
    dict(marker_ids=(1, 1)),
    dict(sigma_m=[0.05, 0.0]),
    dict(jacobian=np.zeros((5, 2, 3))),
    dict(jacobian=np.full((5, 2, 6), np.nan)),
])
def test_malformed_survey_terms_raise_value_error(bad):
    good = dict(marker_ids=(1, 2), sigma_m=[0.05, 0.05], jacobian=np.zeros((5, 2, 6)))
    with pytest.raises(ValueError):
        SurveyTerms(**{**good, **bad})
    with pytest.raises(ValueError, match="a jacobian per frame read"):
        filter_track(*_valid(4), FilterOptions(), "roller", survey=SurveyTerms(**good))


def test_a_misfit_teaches_the_survey_layout_a_hover_cannot(rng):
    """A hover through 4 markers weighted unequally: positions alone cannot split the
    survey errors, a misfit (pixels of the layout's differences, 0.1 px) can, all but
    their mean; the target's error shrinks to that mean's share, its sigma with it."""
    n, white_m, sigma_m = 250, 0.003, 0.05
    t, truth = back_and_forth(n, speed_mps=0.5)
    weights = np.array([0.4, 0.3, 0.2, 0.1])
    jacobian_xy = np.zeros((n, 2, 8))
    for k, w in enumerate(weights):
        jacobian_xy[:, :, 2 * k:2 * k + 2] = w * np.eye(2)
    base = survey_terms(sigma_m, jacobian_xy)
    # misfit rows: differences between markers' x and y, 50 px per metre (zero-sum: no rigid part)
    layout = np.zeros((6, 12))
    for row, (a, b) in enumerate([(0, 1), (1, 2), (2, 3)]):
        for axis in range(2):
            layout[2 * row + axis, 3 * a + axis], layout[2 * row + axis, 3 * b + axis] = 50.0, -50.0
    errors, errors_with, within_with = [], [], []
    for _ in range(20):
        delta = rng.normal(0, sigma_m, 12)
        measured = truth + np.einsum("nij,j->ni", base.jacobian, delta) + rng.normal(0, white_m, (n, 2))
        misfits = [None] * n
        misfits[0] = SurveyMisfit(layout @ delta + rng.normal(0, 0.1, 6), layout, 0.1)
        with_misfit = SurveyTerms(base.marker_ids, base.sigma_m, base.jacobian, tuple(misfits))
        plain = filter_track(t, np.arange(n), measured, np.full(n, white_m), FilterOptions(), "paver", survey=base)
        learnt = filter_track(t, np.arange(n), measured, np.full(n, white_m), FilterOptions(), "paver",
                              survey=with_misfit)
        assert learnt.counts["misfits"] == 1
        errors.append(plain.site_t_target[:, :2] - truth)
        errors_with.append(learnt.site_t_target[:, :2] - truth)
        within_with.append(np.abs(errors_with[-1]) <= learnt.std_m[:, :2])
    # measured: 4.5 cm RMS without, 3.7 cm with (the mean's share alone: 3.5 cm); 1-sigma holds 0.69
    assert rms(np.concatenate(errors_with)) < 0.9 * rms(np.concatenate(errors))
    assert 0.55 < np.mean(within_with) < 0.8
