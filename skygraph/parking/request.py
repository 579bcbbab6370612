"""`ParkRequest`: every option of `skygraph park`, typed and checked.

A request is checked when it is made: a bad field raises `InputError` or
`ConfigError` with the line the command prints for the same mistake
(`--working-width: expected at least 64 pixels, got 10`). Files are not opened
here; `run_park` (skygraph.parking.run) reads them and names the one that is
wrong.

This module stays light (no numpy or OpenCV at import): the CLI and the scripts
build requests before anything heavy is needed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from skygraph.errors import ConfigError, InputError

METHODS = ("scale", "smoother")
"""Distance methods (the same as skygraph.parking.park.METHODS)."""
TRACKERS = ("homography", "centre")
DETECTOR_BACKENDS = ("auto", "opencv", "apriltag")

#: Request fields that hold a path (a str given for one is made a Path).
PATH_FIELDS = ("video", "camera", "vehicle", "out", "detector_params")


@dataclass(frozen=True)
class ParkRequest:
    """One `skygraph park` run: the flight's files, the method and its options."""

    video: Path
    """The flight video (VIDEO)."""
    camera: Path
    """camera.yaml: the intrinsics, OpenCV FileStorage (--camera)."""
    vehicle: Path
    """vehicle.yaml: the car's roof marker and body (--vehicle)."""
    out: Path
    """Output directory, created if missing (--out)."""
    method: str = "scale"
    """scale (the parking thesis's pixels per centimetre) or smoother (a factor graph) (--method)."""
    spot_size_m: tuple[float, float] = (2.5, 5.0)
    """Spot width (separator centre to centre) and depth (entrance to the back line's centre),
    metres (--spot-size)."""
    perimeter_law: tuple[float, float] | Path | None = None
    """Equation 3.1, m_px = a / h^b: (a, b), or the JSON file scripts/fit_perimeter_law.py
    writes; None: the ideal pinhole's (--perimeter-law)."""
    tracker: str = "homography"
    """Spot ids: homography (centres compared in the map's ground plane) or centre (centre
    distance between consecutive frames) (--tracker)."""
    working_width_px: int = 1920
    """Spots are found on frames downscaled to this width, at least 64; never upscaled (--working-width)."""
    detector_params: Path | None = None
    """detector.yaml: cv2.aruco.DetectorParameters fields; None for the defaults (--params)."""
    detector_backend: str = "auto"
    """auto, opencv or apriltag (--backend)."""
    max_frames: int | None = None
    """Stop after the first N frames; None reads the whole video (--max-frames)."""
    log_image_rate_hz: float = 5.0
    """JPEG frames per second of video in run.mcap; 0 logs none (--log-image-rate)."""
    log_image_width_px: int = 1280
    """Logged frames are downscaled to at most this width, at least 16 (--log-image-width)."""
    log_start_time_ns: int | None = None
    """Absolute time of the first frame in run.mcap, ns since the Unix epoch; None: from 0 (--log-start-time)."""

    def __post_init__(self):
        for name in PATH_FIELDS:
            value = getattr(self, name)
            if isinstance(value, str):
                object.__setattr__(self, name, Path(value))
        if isinstance(self.perimeter_law, str):
            object.__setattr__(self, "perimeter_law", Path(self.perimeter_law))
        _choose("--method", self.method, METHODS)
        _choose("--tracker", self.tracker, TRACKERS)
        _choose("--backend", self.detector_backend, DETECTOR_BACKENDS)
        if self.max_frames is not None and self.max_frames < 1:
            raise InputError("--max-frames", f"expected a positive number of frames, got {self.max_frames}")
        if self.working_width_px < 64:
            raise InputError("--working-width", f"expected at least 64 pixels, got {self.working_width_px}")
        if self.log_start_time_ns is not None and self.log_start_time_ns < 0:
            raise InputError("--log-start-time", f"expected a time after 1970, got {self.log_start_time_ns} ns")
        self.log_settings()  # the --log-* values' own ranges
        self.spot_geometry()
        if isinstance(self.perimeter_law, tuple):
            self.given_perimeter_law()

    def log_settings(self):
        """skygraph.logs.base.LogSettings of the --log-* fields."""
        # Imported here: the log writer pulls in MCAP and OpenCV, which making a request does not need.
        from skygraph.logs.base import log_settings_from_options

        return log_settings_from_options(self.log_image_rate_hz, self.log_image_width_px,
                                         self.log_start_time_ns or 0)

    def spot_geometry(self):
        """skygraph.frontend.spots.SpotGeometry of `spot_size_m`."""
        from skygraph.frontend.spots import SpotGeometry

        width_m, depth_m = self.spot_size_m
        try:
            return SpotGeometry(width_m, depth_m)
        except ValueError as exc:
            raise ConfigError("--spot-size", str(exc)) from None

    def given_perimeter_law(self):
        """The PerimeterLaw of an (a, b) `perimeter_law` (a file's is read by run_park)."""
        from skygraph.frontend.vehicle_pose import PerimeterLaw

        a, b = self.perimeter_law
        try:
            return PerimeterLaw(a, b, None, "given")
        except ValueError as exc:
            raise ConfigError("--perimeter-law", str(exc)) from None


def _choose(option: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise InputError(option, f"expected one of {', '.join(choices)}, got {value!r}")
