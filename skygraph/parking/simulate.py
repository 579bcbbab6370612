"""Writing a simulated parking flight in the contract's layout (`skygraph simulate parking`).

DIR/video.mp4, DIR/camera.yaml (what the operator believes: the true camera
unless a calibration error is asked for), DIR/vehicle.yaml, and under
DIR/truth/, all in the map frame (the vehicle origin at frame 0, x forward,
y left): vehicle.csv (t,frame,x,y,yaw: the vehicle origin, yaw in radians),
spots.csv (spot_id,corner,x,y: the four inner corners of every spot, plus
`paint`, the paint coverage left at the corner, 0 where worn through),
camera.csv (as skygraph track writes it), spot_visibility.csv
(frame,spot_id,corner,visible: in the image and not hidden by a car, plus
`in_view`), camera_true.yaml and simulation.json (configuration, target spot,
figures).

`ParkingSimulationRequest` and `run_parking_simulation` are the pipeline behind
`skygraph simulate parking`; `parking_config` builds its configuration with
errors that name the command's options.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skygraph.datasets.parking import ParkingConfig, ParkingFlight, simulate_parking
from skygraph.datasets.parking_lot import LotLayout
from skygraph.datasets.scene import invert, marker_area_ratio
from skygraph.datasets.video_writer import VideoWriter
from skygraph.frontend.types import Vehicle
from skygraph.config import save_camera, vehicle_to_yaml
from skygraph.outputs import atomic_write_text, write_camera_csv, write_csv, write_json
from skygraph.simulation import (
    camera_model, check_crf, check_finite, check_frame_width, check_out_dir, flight_folder, option_error,
)

VEHICLE_TRUTH_COLUMNS = ("t", "frame", "x", "y", "yaw")
SPOT_COLUMNS = ("spot_id", "corner", "x", "y")
VISIBILITY_COLUMNS = ("frame", "spot_id", "corner", "visible")


def vehicle_of(flight: ParkingFlight) -> Vehicle:
    v = flight.vehicle
    return Vehicle(v.dictionary, v.marker_id, v.marker_size_m, v.marker_height_m, v.length_m, v.width_m,
                   v.rear_overhang_m, tuple(float(c) for c in v.marker_offset_m), float(v.marker_yaw_deg))


@dataclass(frozen=True)
class ParkingSimulationOutcome:
    """What a simulated parking flight wrote, and its figures."""

    out_dir: Path
    frames: int
    seconds_per_frame: float
    """Wall time per frame, rendering and encoding."""
    marker_area_ratio: float
    """Mean S_m (roof marker image area / image area) while wholly in view; NaN if never."""
    marker_in_view: float
    """Fraction of frames with the whole roof marker in the image."""
    corners_visible: float
    """Mean spot corners visible per frame (in view, not hidden by a car)."""
    video_backend: str
    spots: int
    """Spots painted on the lot."""
    target_spot_id: int
    """The spot the car parks in."""


def write_parking_truth(flight: ParkingFlight, out_dir: Path) -> None:
    """Everything but the video: known before a frame is rendered, so an interrupted
    run still leaves consistent configuration and truth."""
    truth = out_dir / "truth"
    truth.mkdir(parents=True, exist_ok=True)
    note = "simulated 4K camera, 55 deg horizontal field of view (skygraph simulate parking)"
    if not flight.config.calibration_error.is_zero:
        note += "; deliberately wrong calibration, see truth/camera_true.yaml"
    save_camera(out_dir / "camera.yaml", camera_model(flight.reported_camera), note)
    save_camera(truth / "camera_true.yaml", camera_model(flight.camera), "the camera the frames were rendered with")
    atomic_write_text(out_dir / "vehicle.yaml", vehicle_to_yaml(vehicle_of(flight)))

    frames = np.arange(flight.frames)
    write_camera_csv(truth / "camera.csv", flight.t_s, frames, flight.map_T_cam)
    write_csv(truth / "vehicle.csv", VEHICLE_TRUTH_COLUMNS,
              ((float(t), int(f), *pose) for t, f, pose in zip(flight.t_s, frames, flight.vehicle_xy_yaw)))
    corners, paint = flight.spot_corners_map, flight.spot_paint
    write_csv(truth / "spots.csv", (*SPOT_COLUMNS, "paint"),
              ((int(spot_id), c, *corners[i, c], float(paint[i, c]))
               for i, spot_id in enumerate(flight.spot_ids) for c in range(4)))
    in_view, visible = flight.corner_visibility
    ids = flight.spot_ids
    write_csv(truth / "spot_visibility.csv", (*VISIBILITY_COLUMNS, "in_view"),
              ((f, int(ids[i]), c, int(visible[f, i, c]), int(in_view[f, i, c]))
               for f in range(flight.frames) for i in range(len(ids)) for c in range(4)))


def marker_figures(flight: ParkingFlight) -> tuple[float, float]:
    """(mean S_m of the roof marker while wholly in view, fraction of frames it is)."""
    ratios = np.array([marker_area_ratio(flight.camera, invert(flight.map_T_cam[f]), flight.marker_corners_map(f))
                       for f in range(flight.frames)])
    seen = np.isfinite(ratios)
    return (float(ratios[seen].mean()) if seen.any() else float("nan")), float(seen.mean())


def write_parking(flight: ParkingFlight, out_dir: str | Path, crf: int = 18) -> ParkingSimulationOutcome:
    from tqdm import tqdm

    out_dir = Path(out_dir)
    write_parking_truth(flight, out_dir)
    camera = flight.camera
    started = time.perf_counter()
    with VideoWriter(out_dir / "video.mp4", camera.width_px, camera.height_px, flight.config.fps, crf=crf) as video:
        for frame in tqdm(range(flight.frames), desc="simulate", unit="frame", file=sys.stderr, disable=None):
            video.write(flight.render_frame(frame))
    elapsed = time.perf_counter() - started

    ratio, in_view = marker_figures(flight)
    visible = float(flight.corner_visibility[1].reshape(flight.frames, -1).sum(axis=1).mean())
    report = ParkingSimulationOutcome(out_dir, flight.frames, elapsed / flight.frames, ratio, in_view, visible,
                                      video.backend, len(flight.lot.spots), int(flight.target_spot_id))
    write_json(out_dir / "truth" / "simulation.json", {
        "scenario": "parking",
        "config": dataclasses.asdict(flight.config),
        "image_size": [camera.width_px, camera.height_px],
        "target_spot_id": flight.target_spot_id,
        "parked_cars": len(flight.lot.cars),
        "stray_marker_ids": list(flight.stray_marker_ids),
        "manoeuvre_end_s": flight.manoeuvre.end_s,
        "seconds_per_frame": report.seconds_per_frame,
        "marker_area_ratio": report.marker_area_ratio,
        "marker_in_view": report.marker_in_view,
        "corners_visible_per_frame": report.corners_visible,
        "video_backend": report.video_backend,
    })
    return report


# ---------------------------------------------------------------------------
# the pipeline: request -> files

#: ParkingConfig (and LotLayout, EgoVehicle) field -> the `skygraph simulate` option that sets it.
OPTION_OF_FIELD = {
    "seed": "--seed", "frames": "--frames", "fps": "--fps", "width_px": "--width", "altitude_m": "--altitude",
    "speed_mps": "--speed", "occupancy": "--occupancy", "wear": "--wear", "supersample": "--supersample",
    "dictionary": "--dictionary", "marker_id": "--dictionary", "spot_width_m": "--spot-size",
    "spot_depth_m": "--spot-size", "layout": "--spot-size", "turn_radius_m": "--spot-size",
    "kind": "--lot", "double_gap_m": "--lot", "angle_deg": "--lot", "follow_yaw": "--follow-yaw", "reverse": "--reverse",
    "readout_time_s": "--readout", "lens": "--lens",
}
#: Fields refused as NaN or infinite before ParkingConfig's range checks, which would give another reason.
FINITE_FIELDS = ("altitude_m", "fps", "speed_mps", "occupancy", "wear", "readout_time_s")


def parking_config(spot_size_m: tuple[float, float] | None = None, dictionary: str | None = None,
                   lot_kind: str | None = None, **fields) -> ParkingConfig:
    """ParkingConfig from its fields, the spot size (width, depth, metres) and kind of spot
    (skygraph.datasets.parking_lot.LOT_KINDS) of its LotLayout and the roof marker's dictionary
    of its EgoVehicle (None: their defaults). A bad value raises ConfigError
    naming the option that sets it: NaN or infinite numbers first, then a width H.264 cannot
    encode, then the configuration's own checks."""
    from skygraph.datasets.parking import EgoVehicle

    check_finite({OPTION_OF_FIELD[name]: fields[name] for name in FINITE_FIELDS if name in fields})
    check_frame_width(fields.get("width_px", ParkingConfig.width_px))
    try:
        if spot_size_m is not None or lot_kind is not None:
            layout = fields.get("layout", LotLayout())
            if spot_size_m is not None:
                layout = dataclasses.replace(layout, spot_width_m=spot_size_m[0], spot_depth_m=spot_size_m[1])
            if lot_kind is not None:
                layout = dataclasses.replace(layout, kind=lot_kind)
            fields["layout"] = layout
        if dictionary is not None:
            fields["vehicle"] = EgoVehicle(dictionary=dictionary)
        return ParkingConfig(**fields)
    except ValueError as exc:
        raise option_error(exc, OPTION_OF_FIELD, "simulate parking") from None


@dataclass(frozen=True)
class ParkingSimulationRequest:
    """A parking flight to render and write in the contract's layout (`skygraph simulate parking`)."""

    out: Path
    """Output directory, created if missing (a file there is refused): video.mp4, camera.yaml,
    vehicle.yaml and truth/."""
    flight: ParkingConfig = field(default_factory=ParkingConfig)
    """The lot, the car and its manoeuvre, the drone, camera and noise. `parking_config` builds
    one whose errors name the command's options."""
    crf: int = 18
    """H.264 constant rate factor of video.mp4, 0..51, lower is better."""

    def __post_init__(self):
        object.__setattr__(self, "out", Path(self.out))
        if not isinstance(self.flight, ParkingConfig):
            raise TypeError(f"flight: expected a ParkingConfig (the parking scenario's), "
                            f"got {type(self.flight).__name__}")
        check_frame_width(self.flight.width_px)
        check_crf(self.crf)


def run_parking_simulation(request: ParkingSimulationRequest) -> ParkingSimulationOutcome:
    """Simulate the flight and write it. The configuration and truth are written before the
    first frame is rendered, so a run stopped by Ctrl-C leaves them and a playable video of the
    frames rendered; the KeyboardInterrupt goes on to the caller."""
    check_out_dir(request.out)
    try:
        flight = simulate_parking(request.flight)
    except ValueError as exc:
        raise option_error(exc, OPTION_OF_FIELD, "simulate parking") from None
    with flight_folder(request.out):
        return write_parking(flight, request.out, crf=request.crf)
