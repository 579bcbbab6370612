"""Writing a simulated flight in the contract's layout (`skygraph simulate`).

DIR/video.mp4, DIR/camera.yaml (what the operator believes: the true camera
unless a calibration error is asked for), DIR/site.yaml (the survey: noisy
positions, each marker's sigma), and under DIR/truth/: <target>.csv (marker
centre per frame, plus a `visible` column), camera.csv, site_true.yaml (true
positions), camera_true.yaml (the camera the frames were rendered with) and
simulation.json (the configuration and the figures printed at the end).

Also the parsers of the --noise and --calibration-error specs, so the CLI and
the demo share them.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.paving import PavingConfig, PavingFlight, simulate_paving
from datasets.render import Degradations
from datasets.scene import CalibrationError, PinholeCamera
from datasets.video_writer import VideoWriter
from frontend.types import CameraModel, FeatureMarker, Site, Target
from skygraph.config import save_camera, site_to_yaml
from skygraph.errors import ConfigError
from skygraph.outputs import TRUTH_TARGET_COLUMNS, atomic_write_text, write_camera_csv, write_csv, write_json

# ---------------------------------------------------------------------------
# option specs

NOISE_PRESETS: dict[str, Degradations] = {
    "none": Degradations(),
    "mild": Degradations(sensor_noise_dn=1.5, exposure_s=1 / 500, gain_variation=0.05, optics_blur_px=0.5, distractors=4),
    "harsh": Degradations(sensor_noise_dn=4.0, exposure_s=1 / 100, gain_variation=0.15, jpeg_quality=70,
                          optics_blur_px=0.8, occluders=2, distractors=8),
}
_NOISE_KEYS = {
    "sensor": ("sensor_noise_dn", float), "exposure": ("exposure_s", float), "gain": ("gain_variation", float),
    "jpeg": ("jpeg_quality", int), "blur": ("optics_blur_px", float), "occluders": ("occluders", int),
    "distractors": ("distractors", int),
}
NOISE_HELP = ("none, mild or harsh, and/or comma-separated KEY=VALUE: sensor=DN (read-noise sigma), "
              "exposure=S (shutter time, e.g. 1/250: motion blur), gain=F (exposure drift), jpeg=Q, blur=PX "
              "(lens blur sigma), occluders=N, distractors=N; e.g. 'mild,jpeg=80'")

#: "mild" calibration error at 4K; pixel terms scale with the width.
_MILD_CALIBRATION_4K = {"f": 0.003, "cx": 4.0, "cy": -3.0, "k1": 0.006}
CALIBRATION_HELP = ("none, mild, or comma-separated KEY=VALUE of what camera.yaml gets wrong: f=REL (focal, "
                    "e.g. 0.5%%), cx=PX, cy=PX (principal point, pixels of the written image), k1, k2, p1, p2, k3 "
                    "(added to the true coefficients)")
_DIST_KEYS = ("k1", "k2", "p1", "p2", "k3")


def _number(option: str, key: str, text: str) -> float:
    text = text.strip()
    try:
        if text.endswith("%"):
            return float(text[:-1]) / 100.0
        if "/" in text:
            numerator, denominator = text.split("/", 1)
            return float(numerator) / float(denominator)
        value = float(text)
    except (ValueError, ZeroDivisionError):
        raise ConfigError(option, f"{key}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise ConfigError(option, f"{key}: expected a finite number, got {text!r}")
    return value


def _items(option: str, spec: str):
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        key, sep, value = item.partition("=")
        yield key.strip().lower(), (value if sep else None)


def parse_noise(spec: str) -> Degradations:
    """A --noise spec as Degradations; ConfigError('--noise', ...) when malformed."""
    result = Degradations()
    for key, value in _items("--noise", spec):
        if value is None:
            if key not in NOISE_PRESETS:
                raise ConfigError("--noise", f"expected a preset ({', '.join(NOISE_PRESETS)}) or KEY=VALUE, got {key!r}")
            result = NOISE_PRESETS[key]
            continue
        if key not in _NOISE_KEYS:
            raise ConfigError("--noise", f"unknown key {key!r} (expected {', '.join(_NOISE_KEYS)})")
        field_name, kind = _NOISE_KEYS[key]
        number = _number("--noise", key, value)
        if kind is int and not float(number).is_integer():
            raise ConfigError("--noise", f"{key}: expected a whole number, got {value!r}")
        try:
            result = dataclasses.replace(result, **{field_name: kind(number)})
        except ValueError as exc:
            raise ConfigError("--noise", f"{key}={value}: {exc}") from None
    return result


def parse_calibration_error(spec: str, width_px: int) -> CalibrationError:
    """A --calibration-error spec; pixel terms are pixels of the written image."""
    values: dict[str, float] = {}
    for key, value in _items("--calibration-error", spec):
        if value is None:
            if key == "none":
                values = {}
            elif key == "mild":
                scale = width_px / 3840
                values = {k: (v * scale if k in ("cx", "cy") else v) for k, v in _MILD_CALIBRATION_4K.items()}
            else:
                raise ConfigError("--calibration-error", f"expected none, mild or KEY=VALUE, got {key!r}")
            continue
        if key not in ("f", "cx", "cy", *_DIST_KEYS):
            raise ConfigError("--calibration-error", f"unknown key {key!r} (expected f, cx, cy, {', '.join(_DIST_KEYS)})")
        values[key] = _number("--calibration-error", key, value)
    dist = [values.get(k, 0.0) for k in _DIST_KEYS]
    while dist and dist[-1] == 0.0:
        dist.pop()
    try:
        return CalibrationError(values.get("f", 0.0), values.get("cx", 0.0), values.get("cy", 0.0), tuple(dist))
    except ValueError as exc:
        raise ConfigError("--calibration-error", str(exc)) from None


# ---------------------------------------------------------------------------
# conversion to the contract's types


def camera_model(camera: PinholeCamera) -> CameraModel:
    return CameraModel(camera.width_px, camera.height_px, camera.camera_matrix, camera.dist_coeffs)


def site_of(flight: PavingFlight, surveyed: bool = True) -> Site:
    """The site as the survey has it (noisy positions), or as it truly is."""
    features = tuple(
        FeatureMarker(m.marker_id, m.surveyed_site_t_marker if surveyed else m.site_t_marker, m.sigma_m)
        for m in flight.markers
    )
    targets = tuple(
        Target(t.name, t.marker_id, t.marker_height_m, t.marker_size_m, t.kind, t.working_width_m) for t in flight.targets
    )
    return Site(flight.config.dictionary, flight.config.marker_size_m, features, targets)


# ---------------------------------------------------------------------------
# writing


@dataclass(frozen=True)
class SimulationReport:
    out_dir: Path
    frames: int
    seconds_per_frame: float
    """Wall time per frame, rendering and encoding."""
    feature_area_ratio: float
    """Mean S_m of the feature markers in view."""
    target_area_ratio: dict[str, float]
    """Mean S_m of each target while wholly in view (NaN if never)."""
    video_backend: str


def write_truth(flight: PavingFlight, out_dir: Path) -> None:
    """Everything but the video: known before a single frame is rendered, so an
    interrupted run still leaves consistent configuration and truth."""
    truth = out_dir / "truth"
    truth.mkdir(parents=True, exist_ok=True)
    reported = camera_model(flight.reported_camera)
    note = "simulated DJI-like camera (skygraph simulate paving)"
    if not flight.config.calibration_error.is_zero:
        note += "; deliberately wrong calibration, see truth/camera_true.yaml"
    save_camera(out_dir / "camera.yaml", reported, note)
    save_camera(truth / "camera_true.yaml", camera_model(flight.camera), "the camera the frames were rendered with")
    atomic_write_text(out_dir / "site.yaml", site_to_yaml(site_of(flight, surveyed=True)))
    atomic_write_text(truth / "site_true.yaml", site_to_yaml(site_of(flight, surveyed=False)))
    frames = np.arange(flight.frames)
    write_camera_csv(truth / "camera.csv", flight.t_s, frames, flight.world_T_cam)
    for target in flight.targets:
        visible = flight.target_visible(target).astype(int)
        rows = ((float(t), int(f), *p, int(v)) for t, f, p, v in zip(flight.t_s, frames, target.site_t_target, visible))
        write_csv(truth / f"{target.name}.csv", (*TRUTH_TARGET_COLUMNS, "visible"), rows)


def write_paving(flight: PavingFlight, out_dir: str | Path, crf: int = 18) -> SimulationReport:
    from tqdm import tqdm

    out_dir = Path(out_dir)
    write_truth(flight, out_dir)
    camera = flight.camera
    started = time.perf_counter()
    with VideoWriter(out_dir / "video.mp4", camera.width_px, camera.height_px, flight.config.fps, crf=crf) as video:
        for frame in tqdm(range(flight.frames), desc="simulate", unit="frame", file=sys.stderr, disable=None):
            video.write(flight.render_frame(frame))
    elapsed = time.perf_counter() - started

    target_ratios = {}
    for target in flight.targets:
        values = [flight.area_ratios(i).get(target.marker_id) for i in range(0, flight.frames, 10)]
        values = [v for v in values if v is not None]
        target_ratios[target.name] = float(np.mean(values)) if values else float("nan")
    report = SimulationReport(out_dir, flight.frames, elapsed / flight.frames, flight.feature_area_ratio(),
                              target_ratios, video.backend)
    config = dataclasses.asdict(flight.config)
    write_json(out_dir / "truth" / "simulation.json", {
        "scenario": "paving",
        "config": config,
        "image_size": [camera.width_px, camera.height_px],
        "seconds_per_frame": report.seconds_per_frame,
        "feature_area_ratio": report.feature_area_ratio,
        "target_area_ratio": report.target_area_ratio,
        "distractor_ids": list(flight.distractor_ids),
        "video_backend": report.video_backend,
    })
    return report


#: PavingConfig field -> the CLI option that sets it.
OPTION_OF_FIELD = {
    "seed": "--seed", "frames": "--frames", "fps": "--fps", "width_px": "--width", "altitude_m": "--altitude",
    "target": "--target", "speed_mps": "--speed", "survey_sigma_m": "--survey-sigma", "dictionary": "--dictionary",
    "pass_length_m": "--pass-length", "gimbal_pitch_deg": "--gimbal-pitch", "supersample": "--supersample",
}


def paving_config(**options) -> PavingConfig:
    """PavingConfig from CLI options, with ConfigError naming the option."""
    try:
        return PavingConfig(**options)
    except ValueError as exc:
        field_name, _, message = str(exc).partition(": ")
        option = OPTION_OF_FIELD.get(field_name)
        raise ConfigError(option, message if option else str(exc)) from None


def simulate_and_write(config: PavingConfig, out_dir: str | Path, crf: int = 18) -> SimulationReport:
    try:
        flight = simulate_paving(config)
    except ValueError as exc:
        field_name, _, message = str(exc).partition(": ")
        option = OPTION_OF_FIELD.get(field_name)
        raise ConfigError(option, message if option else str(exc)) from None
    return write_paving(flight, out_dir, crf)
