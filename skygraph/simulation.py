"""What the two simulated scenarios (paving, parking) share when they write a flight.

The checks on the options the written video depends on (an even 16:9 frame for
H.264, the encoder's quality range, finite numbers, an output directory), the
conversion of a simulator's `ValueError` into a `ConfigError` naming the option
that set the field, and the simulator's camera as the contract's `CameraModel`.
Errors name the `skygraph simulate` options, so the command and a request made
in code report a bad value with the same line.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Iterator, Mapping

from skygraph.datasets.scene import PinholeCamera
from skygraph.errors import ConfigError
from skygraph.frontend.types import CameraModel

#: The simulated camera's full frame; a narrower image keeps its aspect ratio.
FULL_WIDTH_PX, FULL_HEIGHT_PX = 3840, 2160


def frame_height_px(width_px: int) -> int:
    """Image height of the simulated 16:9 camera scaled to `width_px`."""
    return round(FULL_HEIGHT_PX * width_px / FULL_WIDTH_PX)


def check_finite(values: Mapping[str, float]) -> None:
    """ConfigError(option, ...) for the first option whose value is NaN or infinite."""
    for option, value in values.items():
        if not math.isfinite(value):
            raise ConfigError(option, f"expected a finite number, got {value}")


def check_frame_width(width_px: int) -> None:
    """H.264 needs an even width and height."""
    if width_px % 2 or frame_height_px(width_px) % 2:
        raise ConfigError("--width", f"expected a width giving an even 16:9 image (H.264), e.g. 640, 960, 1920, "
                                     f"3840; got {width_px}")


def check_crf(crf: int) -> None:
    """The H.264 constant rate factor's range."""
    if not 0 <= crf <= 51:
        raise ConfigError("--crf", f"expected 0..51, got {crf}")


def check_out_dir(out: Path) -> None:
    """The output directory may exist, but not as a file."""
    if out.exists() and not out.is_dir():
        raise ConfigError(out, "exists and is not a directory")


@contextlib.contextmanager
def flight_folder(out: Path) -> Iterator[None]:
    """DIR for a simulated flight: a skygraph.rundir.RunFolder of `simulate` (refused when it
    holds another command's files, locked, the previous flight's files removed). Every file
    written under it is listed in DIR/manifest.json when the writing ends; after Ctrl-C or
    an error, video.mp4 (the frames rendered until then) is listed partial."""
    from skygraph.rundir import LOCK, MANIFEST, RunFolder

    def list_files(partial: bool) -> None:
        for path in sorted(p for p in out.rglob("*") if p.is_file()):
            name = path.relative_to(out).as_posix()
            if name not in (LOCK, MANIFEST) and not path.name.startswith("."):
                folder.wrote(name, partial=partial and name == "video.mp4")

    with RunFolder(out, "simulate") as folder:
        try:
            yield
        except BaseException:
            list_files(partial=True)
            raise
        list_files(partial=False)


def option_error(exc: ValueError, option_of_field: Mapping[str, str], fallback: str | None = None) -> ConfigError:
    """A simulator's `ValueError("field: message")` as ConfigError naming the option that sets
    the field; a field no option sets keeps the whole message, under `fallback`."""
    field_name, _, message = str(exc).partition(": ")
    option = option_of_field.get(field_name)
    return ConfigError(option, message) if option else ConfigError(fallback, str(exc))


def camera_model(camera: PinholeCamera) -> CameraModel:
    """The simulator's pinhole camera as the contract's CameraModel (what camera.yaml holds,
    its rolling-shutter readout included)."""
    return CameraModel(camera.width_px, camera.height_px, camera.camera_matrix, camera.dist_coeffs,
                       readout_time_s=camera.readout_time_s, distortion_model=camera.distortion_model)
