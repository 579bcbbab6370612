"""Parsers of option values that several commands share (not a command itself).

`--noise` and `--calibration-error` (simulate; the demo and the benchmarks
describe flights the same way) and `--spot-size` (simulate parking, park). Each
turns the text into the typed value a request holds, or raises a ConfigError
naming the option: `skygraph: error: --noise: unknown key 'fog' (...)`.
"""

from __future__ import annotations

import dataclasses
import math

from skygraph.datasets.render import Degradations
from skygraph.datasets.scene import CalibrationError
from skygraph.errors import ConfigError

NOISE_PRESETS: dict[str, Degradations] = {
    "none": Degradations(),
    "mild": Degradations(sensor_noise_dn=1.5, exposure_s=1 / 500, gain_variation=0.05, optics_blur_px=0.5, distractors=4),
    "harsh": Degradations(sensor_noise_dn=4.0, exposure_s=1 / 100, gain_variation=0.15, jpeg_quality=70,
                          optics_blur_px=0.8, occluders=2, distractors=8),
}
#: --noise KEY -> (Degradations field, its type).
NOISE_KEYS = {
    "sensor": ("sensor_noise_dn", float), "exposure": ("exposure_s", float), "gain": ("gain_variation", float),
    "jpeg": ("jpeg_quality", int), "blur": ("optics_blur_px", float), "occluders": ("occluders", int),
    "distractors": ("distractors", int),
}
NOISE_HELP = ("none, mild or harsh, and/or comma-separated KEY=VALUE: sensor=DN (read-noise sigma), "
              "exposure=S (shutter time, e.g. 1/250: motion blur), gain=F (exposure drift), jpeg=Q, blur=PX "
              "(lens blur sigma), occluders=N, distractors=N; e.g. 'mild,jpeg=80'")

#: "mild" calibration error at 4K; pixel terms scale with the width.
MILD_CALIBRATION_4K = {"f": 0.003, "cx": 4.0, "cy": -3.0, "k1": 0.006}
CALIBRATION_HELP = ("none, mild, or comma-separated KEY=VALUE of what camera.yaml gets wrong: f=REL (focal, "
                    "e.g. 0.5%%), cx=PX, cy=PX (principal point, pixels of the written image), k1, k2, p1, p2, k3 "
                    "(added to the true coefficients)")
DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3")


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


def _items(spec: str):
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        key, sep, value = item.partition("=")
        yield key.strip().lower(), (value if sep else None)


def parse_noise(spec: str) -> Degradations:
    """A --noise spec as Degradations; ConfigError('--noise', ...) when malformed."""
    result = Degradations()
    for key, value in _items(spec):
        if value is None:
            if key not in NOISE_PRESETS:
                raise ConfigError("--noise", f"expected a preset ({', '.join(NOISE_PRESETS)}) or KEY=VALUE, got {key!r}")
            result = NOISE_PRESETS[key]
            continue
        if key not in NOISE_KEYS:
            raise ConfigError("--noise", f"unknown key {key!r} (expected {', '.join(NOISE_KEYS)})")
        field_name, kind = NOISE_KEYS[key]
        number = _number("--noise", key, value)
        if kind is int and not float(number).is_integer():
            raise ConfigError("--noise", f"{key}: expected a whole number, got {value!r}")
        try:
            result = dataclasses.replace(result, **{field_name: kind(number)})
        except ValueError as exc:
            raise ConfigError("--noise", f"{key}={value}: {exc}") from None
    return result


def parse_calibration_error(spec: str, width_px: int) -> CalibrationError:
    """A --calibration-error spec; pixel terms are pixels of the written image (`width_px` wide)."""
    values: dict[str, float] = {}
    for key, value in _items(spec):
        if value is None:
            if key == "none":
                values = {}
            elif key == "mild":
                scale = width_px / 3840
                values = {k: (v * scale if k in ("cx", "cy") else v) for k, v in MILD_CALIBRATION_4K.items()}
            else:
                raise ConfigError("--calibration-error", f"expected none, mild or KEY=VALUE, got {key!r}")
            continue
        if key not in ("f", "cx", "cy", *DISTORTION_KEYS):
            raise ConfigError("--calibration-error",
                              f"unknown key {key!r} (expected f, cx, cy, {', '.join(DISTORTION_KEYS)})")
        values[key] = _number("--calibration-error", key, value)
    dist = [values.get(k, 0.0) for k in DISTORTION_KEYS]
    while dist and dist[-1] == 0.0:
        dist.pop()
    try:
        return CalibrationError(values.get("f", 0.0), values.get("cx", 0.0), values.get("cy", 0.0), tuple(dist))
    except ValueError as exc:
        raise ConfigError("--calibration-error", str(exc)) from None


def parse_spot_size(text: str) -> tuple[float, float]:
    """'2.5x5' -> (2.5, 5.0): spot width (separator centre to centre) and depth, metres."""
    width, sep, depth = text.lower().partition("x")
    try:
        values = (float(width), float(depth)) if sep else None
    except ValueError:
        values = None
    if values is None or not all(math.isfinite(v) for v in values):
        raise ConfigError("--spot-size", f"expected WIDTHxDEPTH in metres, e.g. 2.5x5, got {text!r}")
    return values
