"""Camera calibration: OpenCV's own reference results on its own sample images,
view selection over detections, and `skygraph calibrate` end to end."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from skygraph.frontend.calibration import (
    CalibrationOptions,
    CharucoGeometry,
    ChessboardGeometry,
    PatternDetection,
    PatternDetector,
    calibrate,
    describe_view,
    select_views,
)
from skygraph.calibrate import CalibrateRequest, run_calibrate
from skygraph.cli import main
from skygraph.config import load_camera
from skygraph.errors import InputError

# OpenCV modules/python/test/test_calibration.py (opencv/opencv): the 13 left
# images, 9x6 inner corners, square 1.0, flags 0. Its tolerances: rms 0.01,
# camera matrix L1 10 px.
OPENCV_TEST_RMS_PX = 0.196334638034
OPENCV_TEST_K = np.array([[532.80992189, 0.0, 342.4952186], [0.0, 532.93346422, 233.8879292], [0.0, 0.0, 1.0]])
OPENCV_TEST_DIST = np.array([-2.81325576e-01, 2.91130406e-02, 1.21234330e-03, -1.40825372e-04, 1.54865844e-01])

# opencv/opencv samples/data/aruco/tutorial_camera_charuco.yml (moved from
# opencv_contrib modules/aruco/samples/): made from the same 4 ChArUco images
# with the tutorial's marker-first calibration, so only loosely comparable.
TUTORIAL_CHARUCO_FX, TUTORIAL_CHARUCO_FY = 452.51072219637672, 456.76707935146891
TUTORIAL_CHARUCO_CX, TUTORIAL_CHARUCO_CY = 317.70297317353277, 277.75155919135995
TUTORIAL_CHARUCO_RMS_PX = 0.18234905535936044


def _detect_dir(folder, geometry):
    detector = PatternDetector(geometry)
    return [detector.detect(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), p.name) for p in sorted(folder.glob("*.jpg"))]


@pytest.fixture
def left_detections(realdata):
    return _detect_dir(realdata / "chessboard_opencv_left", ChessboardGeometry(9, 6, 1.0))


# ---------------------------------------------------------------------------
# Chessboard: OpenCV's python calibration test


def test_chessboard_calibration_reproduces_opencv_python_test(left_detections):
    result = calibrate(left_detections)
    K = result.camera.camera_matrix
    assert len(result.used_sources) == 13 and not result.rejected
    assert abs(result.rms_px - OPENCV_TEST_RMS_PX) < 0.01
    assert result.camera.fx == pytest.approx(OPENCV_TEST_K[0, 0], rel=0.005)
    assert result.camera.fy == pytest.approx(OPENCV_TEST_K[1, 1], rel=0.005)
    assert np.abs(K - OPENCV_TEST_K).sum() < 10.0
    # OpenCV 5.1 lands 0.006 (L1) from the test's pinned distortion, above the
    # test's own 0.001: k2 and k3 trade off. k1 and the tangential terms agree closely.
    assert result.camera.dist_coeffs[0] == pytest.approx(OPENCV_TEST_DIST[0], abs=2e-3)
    assert np.abs(result.camera.dist_coeffs[2:4] - OPENCV_TEST_DIST[2:4]).max() < 1e-4
    assert result.camera.rms_px == result.rms_px


def test_chessboard_detection_matches_plain_opencv_call_exactly(realdata, left_detections):
    """Same detector settings as OpenCV's test: the same corners, the same fit."""
    pattern = np.zeros((54, 3), np.float32)
    pattern[:, :2] = np.indices((9, 6)).T.reshape(-1, 2)
    image_points = []
    for path in sorted((realdata / "chessboard_opencv_left").glob("*.jpg")):
        gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        found, corners = cv2.findChessboardCorners(gray, (9, 6))
        assert found
        cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1))
        image_points.append(corners.reshape(-1, 2))
    for ours, theirs in zip(left_detections, image_points):
        np.testing.assert_allclose(ours.image_points_px, theirs, atol=1e-4)
    rms, K, dist, _, _ = cv2.calibrateCamera([pattern] * 13, image_points, (640, 480), None, None, flags=0)
    result = calibrate(left_detections)
    assert result.rms_px == pytest.approx(rms, abs=1e-9)
    np.testing.assert_allclose(result.camera.camera_matrix, K, atol=1e-6)


def test_chessboard_found_in_all_26_stereo_images(realdata):
    geometry = ChessboardGeometry(9, 6, 0.025)
    for side in ("left", "right"):
        detections = _detect_dir(realdata / f"chessboard_opencv_{side}", geometry)
        assert len(detections) == 13
        assert all(d.usable and d.image_points_px.shape == (54, 2) for d in detections), side


def test_per_view_errors_combine_to_the_overall_rms(left_detections):
    result = calibrate(left_detections)
    errors, counts = np.array(result.per_view_rms_px), np.array(result.point_counts)
    assert np.sqrt(np.sum(counts * errors**2) / counts.sum()) == pytest.approx(result.rms_px, rel=1e-6)
    assert 0.1 < errors.min() and errors.max() < 0.3


def test_square_size_scales_no_intrinsic(realdata, left_detections):
    in_metres = calibrate(_detect_dir(realdata / "chessboard_opencv_left", ChessboardGeometry(9, 6, 0.025)))
    in_units = calibrate(left_detections)
    np.testing.assert_allclose(in_metres.camera.camera_matrix, in_units.camera.camera_matrix, rtol=1e-5)


def test_model_options_change_the_coefficient_count(left_detections):
    rational = calibrate(left_detections, CalibrationOptions(rational=True))
    fixed_k3 = calibrate(left_detections, CalibrationOptions(fix_k3=True))
    square = calibrate(left_detections, CalibrationOptions(fix_aspect_ratio=True))
    assert rational.camera.dist_coeffs.size == 8
    assert fixed_k3.camera.dist_coeffs[4] == 0.0
    assert square.camera.fx == pytest.approx(square.camera.fy, rel=1e-12)
    # Fewer free parameters never fit better.
    assert rational.rms_px <= calibrate(left_detections).rms_px + 1e-9 <= fixed_k3.rms_px + 1e-9


def test_too_few_views_or_mixed_sizes_are_refused(left_detections):
    with pytest.raises(ValueError, match="at least 3"):
        calibrate(left_detections[:2])
    other = left_detections[2]
    resized = PatternDetection("small.jpg", (320, 240), other.image_points_px / 2, other.object_points_m, other.corner_ids)
    with pytest.raises(ValueError, match="small.jpg: image is 320x240"):
        calibrate([*left_detections[:3], resized])


def test_image_without_pattern_is_rejected_with_reason(left_detections, rng):
    noise = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    blank = PatternDetector(ChessboardGeometry(9, 6, 1.0)).detect(noise, "noise.png")
    assert not blank.usable and blank.rejection == "pattern not found" and blank.image_points_px.shape == (0, 2)
    result = calibrate([*left_detections, blank])
    assert result.rejected == (("noise.png", "pattern not found"),)
    assert "noise.png" not in result.used_sources


# ---------------------------------------------------------------------------
# ChArUco: OpenCV's tutorial calibration set


def test_charuco_tutorial_images_calibrate_near_opencv_tutorial_camera(realdata):
    geometry = CharucoGeometry(5, 7, 0.04, 0.02, "DICT_6X6_250")
    detections = _detect_dir(realdata / "charuco_opencv_calib", geometry)
    assert [len(d.corner_ids) for d in detections] == [24] * 4  # every corner, as PROVENANCE says
    result = calibrate(detections)
    assert 0.1 < result.rms_px < 2 * TUTORIAL_CHARUCO_RMS_PX
    # Four views leave fx uncertain by ~15 px (1 sigma): compare within 3 %.
    assert result.camera.fx == pytest.approx(TUTORIAL_CHARUCO_FX, rel=0.03)
    assert result.camera.fy == pytest.approx(TUTORIAL_CHARUCO_FY, rel=0.03)
    assert abs(result.camera.cx - TUTORIAL_CHARUCO_CX) < 10 and abs(result.camera.cy - TUTORIAL_CHARUCO_CY) < 15
    assert 5 < result.intrinsics_sigma_px[0] < 40


def _charuco_window(image, full: PatternDetection, corner_ids, margin_px=35):
    """The image whitened outside a box around some ChArUco corners (a partial view)."""
    points = full.image_points_px[corner_ids]
    lo, hi = (points.min(axis=0) - margin_px).astype(int), (points.max(axis=0) + margin_px).astype(int)
    partial = np.full_like(image, 255)
    partial[lo[1] : hi[1], lo[0] : hi[0]] = image[lo[1] : hi[1], lo[0] : hi[0]]
    return partial


def test_charuco_partial_views_too_few_corners_rejected_enough_kept(realdata):
    geometry = CharucoGeometry(5, 7, 0.04, 0.02, "DICT_6X6_250")
    detector = PatternDetector(geometry)
    image = cv2.imread(str(realdata / "charuco_opencv_calib" / "img_00.jpg"), cv2.IMREAD_GRAYSCALE)
    full = detector.detect(image, "full")
    assert full.usable and list(full.corner_ids) == list(range(24))

    few = detector.detect(_charuco_window(image, full, [0, 1, 4, 5]), "few")
    assert few.rejection == "only 4 ChArUco corner(s), need 6"

    some = detector.detect(_charuco_window(image, full, [0, 1, 2, 4, 5, 6, 8, 9, 10]), "some")
    assert some.usable and 6 <= len(some.corner_ids) < 24
    # Same corners, same pixels, same board coordinates as in the full view.
    np.testing.assert_allclose(some.image_points_px, full.image_points_px[some.corner_ids], atol=0.05)
    np.testing.assert_allclose(some.object_points_m, full.object_points_m[some.corner_ids])


def test_charuco_board_too_big_for_dictionary_is_refused():
    with pytest.raises(ValueError, match="needs 60 markers, but DICT_4X4_50 has only 50"):
        PatternDetector(CharucoGeometry(11, 11, 0.04, 0.02, "DICT_4X4_50"))


# ---------------------------------------------------------------------------
# View selection (pure over detections)

_K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
_BOARD = ChessboardGeometry(9, 6, 0.03)


def _synthetic_view(rvec, tvec, source: str, rng=None, noise_px=0.0) -> PatternDetection:
    object_points = _BOARD.object_points_m() - [0.12, 0.075, 0.0]  # centred board
    uv, _ = cv2.projectPoints(object_points, np.asarray(rvec, float), np.asarray(tvec, float), _K, None)
    uv = uv.reshape(-1, 2)
    if noise_px:
        uv = uv + rng.normal(0, noise_px, uv.shape)
    assert np.all((uv > 0) & (uv < [640, 480])), source
    return PatternDetection(source, (640, 480), uv, object_points, np.arange(54))


def _random_poses(rng, count):
    poses = []
    while len(poses) < count:
        rvec = rng.uniform(-0.6, 0.6, 3) * [1, 1, 0.5]
        tvec = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.15, 0.15), rng.uniform(0.5, 1.0)])
        try:
            poses.append(_synthetic_view(rvec, tvec, f"pose {len(poses)}"))
        except AssertionError:
            continue  # board partly outside the image
    return poses


def test_selection_keeps_one_view_per_distinct_pose(rng):
    distinct = _random_poses(rng, 10)
    detections = []
    for d in distinct:
        for copy in range(4):  # a board held still: the same pose, sensor noise only
            uv = d.image_points_px + rng.normal(0, 0.1, d.image_points_px.shape)
            detections.append(PatternDetection(f"{d.source} copy {copy}", d.image_size_px, uv, d.object_points_m, d.corner_ids))
    chosen = select_views(detections, max_views=40)
    poses = [detections[i].source.split(" copy")[0] for i in chosen]
    assert sorted(poses) == sorted(d.source for d in distinct)


def test_selection_is_bounded_and_spreads_over_image_and_poses(rng):
    detections = _random_poses(rng, 40)
    descriptors = [describe_view(d) for d in detections]
    chosen = select_views(detections, max_views=8)
    assert len(chosen) == 8 and list(chosen) == sorted(set(chosen))

    def coverage(indices):
        return len(set().union(*(descriptors[i].cells for i in indices)))

    def pose_spread(indices):  # mean distance from each view to its nearest other
        v = np.array([descriptors[i].vector() for i in indices])
        d = np.linalg.norm(v[:, None] - v[None], axis=2) + np.diag([np.inf] * len(indices))
        return d.min(axis=1).mean()

    random_subsets = [rng.choice(40, 8, replace=False) for _ in range(200)]
    assert coverage(chosen) > np.percentile([coverage(s) for s in random_subsets], 90)
    assert pose_spread(chosen) > np.percentile([pose_spread(s) for s in random_subsets], 95)


def test_selection_skips_unusable_views_and_handles_none(rng):
    views = _random_poses(rng, 3)
    missing = PatternDetection("empty", (640, 480), np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0), "pattern not found")
    assert select_views([missing]) == ()
    assert set(select_views([missing, *views])) == {1, 2, 3}


def test_view_tilt_is_signed_and_zero_facing_the_camera():
    facing = describe_view(_synthetic_view([0, 0, 0], [0, 0, 0.8], "facing"))
    left = describe_view(_synthetic_view([0, 0.5, 0], [0, 0, 0.8], "yaw +"))
    right = describe_view(_synthetic_view([0, -0.5, 0], [0, 0, 0.8], "yaw -"))
    down = describe_view(_synthetic_view([0.5, 0, 0], [0, 0, 0.8], "pitch +"))
    assert np.abs(facing.tilt).max() < 1e-6
    assert facing.centre == pytest.approx((0.5, 0.5), abs=1e-6)
    # Rotating about the camera's y axis makes depth change along u, one sign per side.
    assert left.tilt[0] * right.tilt[0] < 0 and abs(left.tilt[1]) < 0.05 * abs(left.tilt[0])
    assert abs(down.tilt[1]) > 10 * abs(down.tilt[0])
    # About tan(tilt) * width / fx.
    assert abs(left.tilt[0]) == pytest.approx(np.tan(0.5) * 640 / 500, rel=0.1)


# ---------------------------------------------------------------------------
# The command line


def _run(argv, capsys):
    code = main(["calibrate", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_cli_images_writes_camera_and_prints_rms(realdata, tmp_path, capsys):
    out = tmp_path / "camera.yaml"
    code, stdout, _ = _run(["--images", str(realdata / "chessboard_opencv_left" / "*.jpg"), "--chessboard", "9x6",
                            "--square", "0.025", "--out", str(out)], capsys)
    assert code == 0
    last = stdout.strip().splitlines()[-1]
    assert last.startswith("RMS reprojection error: ") and last.endswith(" px")
    assert abs(float(last.split()[-2]) - OPENCV_TEST_RMS_PX) < 0.01
    assert "left08.jpg" in stdout and "0.254" in stdout  # the per-image table
    camera = load_camera(out)
    assert (camera.width_px, camera.height_px) == (640, 480)
    assert camera.fx == pytest.approx(OPENCV_TEST_K[0, 0], rel=0.005)
    assert camera.rms_px == pytest.approx(float(last.split()[-2]), abs=5e-4)
    assert camera.dist_coeffs.size == 5


def test_cli_charuco_images(realdata, tmp_path, capsys):
    out = tmp_path / "camera.yaml"
    code, stdout, _ = _run(["--images", str(realdata / "charuco_opencv_calib" / "img_*.jpg"), "--charuco", "5x7",
                            "--dictionary", "DICT_6X6_250", "--marker-length", "0.02", "--square", "0.04",
                            "--out", str(out)], capsys)
    assert code == 0 and "RMS reprojection error" in stdout
    assert load_camera(out).fx == pytest.approx(TUTORIAL_CHARUCO_FX, rel=0.03)


def test_cli_video_picks_one_frame_per_board_pose(realdata, tmp_path, capsys):
    video = tmp_path / "board.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, (640, 480))
    for path in sorted((realdata / "chessboard_opencv_left").glob("*.jpg")):
        image = cv2.imread(str(path))
        for _ in range(3):  # each pose held for three frames
            writer.write(image)
    writer.release()
    out = tmp_path / "camera.yaml"
    code, stdout, _ = _run(["--video", str(video), "--chessboard", "9x6", "--square", "0.025", "--out", str(out)], capsys)
    assert code == 0
    assert "39 searched, board in 39, 13 well-spread view(s) kept" in stdout
    frames = [int(line.split()[1]) for line in stdout.splitlines() if line.startswith("frame ")]
    assert sorted(f // 3 for f in frames) == list(range(13))
    camera = load_camera(out)
    assert abs(camera.rms_px - OPENCV_TEST_RMS_PX) < 0.02  # mp4v re-encoding moves corners a little
    assert camera.fx == pytest.approx(OPENCV_TEST_K[0, 0], rel=0.005)


def test_cli_unreadable_image_is_a_counted_warning(realdata, tmp_path, capsys):
    for path in (realdata / "chessboard_opencv_left").glob("left0[1-4].jpg"):
        shutil.copy(path, tmp_path)
    (tmp_path / "left99.jpg").write_bytes(b"not a jpeg")
    code, stdout, stderr = _run(["--images", str(tmp_path / "*.jpg"), "--chessboard", "9x6", "--square", "0.025",
                                 "--out", str(tmp_path / "camera.yaml")], capsys)
    assert code == 0
    assert "skygraph: warning:" in stderr and "skipped 1 unreadable image(s) of 5: left99.jpg" in stderr
    assert "RMS reprojection error" in stdout


@pytest.fixture
def bad_inputs(realdata, tmp_path):
    left = realdata / "chessboard_opencv_left"
    two = tmp_path / "two"
    two.mkdir()
    for name in ("left01.jpg", "left02.jpg"):
        shutil.copy(left / name, two)
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(3):
        cv2.imwrite(str(blank / f"grey{i}.png"), np.full((480, 640), 128, np.uint8))
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for name in ("left01.jpg", "left02.jpg", "left03.jpg"):
        shutil.copy(left / name, mixed)
    cv2.imwrite(str(mixed / "left04.jpg"), cv2.resize(cv2.imread(str(left / "left04.jpg")), (320, 240)))
    return {"left": str(left / "*.jpg"), "two": str(two / "*.jpg"), "blank": str(blank / "*.png"),
            "mixed": str(mixed / "*.jpg"), "none": str(tmp_path / "nothing" / "*.jpg"),
            "charuco": str(realdata / "charuco_opencv_calib" / "*.jpg"), "out": str(tmp_path / "camera.yaml"),
            "nodir": str(tmp_path / "no" / "camera.yaml"), "video": str(tmp_path / "missing.mp4")}


CHARUCO = ["--charuco", "5x7", "--square", "0.04"]
BAD_CASES = {
    "glob matches nothing": (["--images", "{none}", "--chessboard", "9x6", "--square", "1"], "matches no files"),
    "pattern in no image": (["--images", "{blank}", "--chessboard", "9x6", "--square", "1"], "was found in 0 of 3 image(s)"),
    "pattern in two images": (["--images", "{two}", "--chessboard", "9x6", "--square", "1"], "found in 2 of 2 image(s); calibration needs at least 3"),
    "wrong board size": (["--images", "{charuco}", "--chessboard", "9x6", "--square", "1"], "found in 0 of 4"),
    "malformed COLSxROWS": (["--images", "{left}", "--chessboard", "9by6", "--square", "1"], "--chessboard: expected COLSxROWS of inner corners, such as 9x6, got '9by6'"),
    "too small a chessboard": (["--images", "{left}", "--chessboard", "2x6", "--square", "1"], "--chessboard: expected at least 3x3 inner corners, got 2x6"),
    "malformed charuco size": (["--images", "{charuco}", "--charuco", "5x", "--square", "0.04", "--dictionary", "DICT_6X6_250", "--marker-length", "0.02"], "--charuco: expected COLSxROWS of squares"),
    "unknown dictionary": (["--images", "{charuco}", *CHARUCO, "--dictionary", "DICT_6X6_251", "--marker-length", "0.02"], "--dictionary: unknown marker dictionary 'DICT_6X6_251'"),
    "missing dictionary": (["--images", "{charuco}", *CHARUCO, "--marker-length", "0.02"], "--charuco: a ChArUco board also needs --dictionary"),
    "missing marker length": (["--images", "{charuco}", *CHARUCO, "--dictionary", "DICT_6X6_250"], "--charuco: a ChArUco board also needs --marker-length"),
    "negative square": (["--images", "{left}", "--chessboard", "9x6", "--square", "-0.025"], "--square: expected a positive length in metres, got -0.025"),
    "negative marker": (["--images", "{charuco}", *CHARUCO, "--dictionary", "DICT_6X6_250", "--marker-length", "-0.02"], "--marker-length: expected a positive length"),
    "marker bigger than square": (["--images", "{charuco}", *CHARUCO, "--dictionary", "DICT_6X6_250", "--marker-length", "0.05"], "--marker-length: expected less than the square size"),
    "images of different sizes": (["--images", "{mixed}", "--chessboard", "9x6", "--square", "1"], "left04.jpg: image is 320x240 px, expected 640x480 like left01.jpg"),
    "output directory missing": (["--images", "{left}", "--chessboard", "9x6", "--square", "1", "--out", "{nodir}"], "does not exist"),
    "missing video": (["--video", "{video}", "--chessboard", "9x6", "--square", "1"], "missing.mp4: no such file"),
    "dictionary with chessboard": (["--images", "{left}", "--chessboard", "9x6", "--square", "1", "--dictionary", "DICT_6X6_250"], "--dictionary: only applies to --charuco"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_cli_bad_input_is_one_line_error_exit_2(case, bad_inputs, capsys):
    argv, message = BAD_CASES[case]
    argv = [a.format(**bad_inputs) for a in argv]
    if "--out" not in argv:
        argv += ["--out", bad_inputs["out"]]
    code, stdout, stderr = _run(argv, capsys)
    last = stderr.strip().splitlines()[-1]
    assert code == 2
    assert last.startswith("skygraph: error: ") and message in last, last
    assert "Traceback" not in stderr
    assert not Path(bad_inputs["out"]).exists()


def test_cli_missing_required_option_exits_2(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["calibrate", "--images", "x/*.jpg", "--chessboard", "9x6", "--out", "camera.yaml"])
    assert exit_info.value.code == 2
    assert "--square" in capsys.readouterr().err.strip().splitlines()[-1]


# ---------------------------------------------------------------------------
# the pipeline API: CalibrateRequest -> run_calibrate -> CalibrateOutcome


def test_a_calibrate_request_with_a_bad_field_raises_the_commands_one_line_error(tmp_path):
    board = ChessboardGeometry(9, 6, 0.025)
    with pytest.raises(InputError) as raised:
        CalibrateRequest(board=board, out=tmp_path / "camera.yaml", images="*.jpg", max_views=2)
    assert str(raised.value) == "--max-views: expected at least 3, got 2"
    with pytest.raises(InputError, match="one of --images GLOB and --video FILE"):
        CalibrateRequest(board=board, out=tmp_path / "camera.yaml", images="*.jpg", video="board.mp4")


def test_run_calibrate_writes_the_camera_the_command_writes(realdata, tmp_path, capsys):
    images = str(realdata / "chessboard_opencv_left" / "*.jpg")
    code, stdout, _ = _run(["--images", images, "--chessboard", "9x6", "--square", "0.025", "--max-views", "8",
                            "--out", str(tmp_path / "cli.yaml")], capsys)
    assert code == 0
    outcome = run_calibrate(CalibrateRequest(board=ChessboardGeometry(9, 6, 0.025), out=tmp_path / "api.yaml",
                                             images=images, max_views=8))
    assert (tmp_path / "api.yaml").read_bytes() == (tmp_path / "cli.yaml").read_bytes()
    assert (outcome.kind, outcome.kept) == ("image", 8)
    assert f"images: {outcome.searched} searched, board in {outcome.usable}, 8 well-spread" in stdout
    assert f"RMS reprojection error: {outcome.result.rms_px:.3f} px" in stdout
