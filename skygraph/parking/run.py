"""`run_park`: a `ParkRequest` in, the contract's files in DIR and a `ParkOutcome` out.

The orchestration of `skygraph park`: check and read the inputs (naming the
file that is wrong), stream the video once (skygraph.parking.park.park_frames),
solve (solve_park), then write spots.csv, vehicle.csv, distances.csv, run.mcap
and summary.json into a staging directory that replaces DIR's previous outputs
as one set (skygraph.outputs.StagedOutputs), and report.html last.

Ctrl-C (or SIGTERM) during the video or the log ends the run with what it has:
the files are written, summary.json says `partial`, and the outcome's `partial`
is True. Ctrl-C before the roof marker was ever seen leaves DIR as it was and
raises KeyboardInterrupt.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping

from skygraph.errors import ConfigError, InputError, collect_warnings, sigterm_as_interrupt, warn
from skygraph.parking.request import ParkRequest
from skygraph.timing import Timing

#: Every file a park run may write in DIR: a rerun removes the previous run's that it
#: does not write itself.
PARK_OUTPUTS = ("spots.csv", "vehicle.csv", "distances.csv", "run.mcap", "summary.json", "report.html")


@dataclass(frozen=True)
class ParkOutcome:
    """What a park run wrote, and how it went."""

    request: ParkRequest
    written: tuple[Path, ...]
    """Every file the run wrote in the output directory, report.html last."""
    summary: Mapping[str, Any]
    """The content of DIR/summary.json: frames, spots found, corners mapped, the options, ..."""
    method: str
    """The method whose numbers the outputs hold: the request's, or scale after a fallback."""
    timings: Mapping[str, Timing]
    """Wall and CPU time of each stage: pass1 (the video), solve, log."""
    partial: bool
    """True when Ctrl-C or SIGTERM cut the run short: the files hold the frames read until then."""
    warnings: tuple[str, ...]
    """The run's warnings, in order (each printed by the CLI after `skygraph: warning: `)."""
    report: Path
    """DIR/report.html."""

    @property
    def status_line(self) -> str:
        """The run in one line, as `skygraph park` prints it: frames, method, each stage's wall
        time, spots and corners found, frames with the car placed."""
        record = self.summary
        stages = ", ".join(f"{name} {t.wall_s:.1f} s" for name, t in self.timings.items())
        return (f"parked {record['frames_read']} frames with {self.method} ({stages}): {record['spots_found']} "
                f"spots, {record['corners_mapped']} corners mapped, {record['corners_per_frame']['mean']} corners a "
                f"frame, car placed in {record['frames_with_vehicle']} frames")


def read_perimeter_law(path: Path):
    """The PerimeterLaw of the JSON file scripts/fit_perimeter_law.py writes (numbers a and b)."""
    from skygraph.frontend.vehicle_pose import PerimeterLaw

    if not path.is_file():
        raise InputError("--perimeter-law", f"expected A,B (two numbers) or a JSON file, got {str(path)!r}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return PerimeterLaw(float(data["a"]), float(data["b"]), data.get("r2"), str(path))
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        detail = f"missing {exc}" if isinstance(exc, KeyError) else str(exc).splitlines()[0]
        raise ConfigError(path, f"expected JSON with numbers a and b (scripts/fit_perimeter_law.py), "
                                f"{detail}") from None


def perimeter_law_of(request: ParkRequest, camera, vehicle):
    """The request's PerimeterLaw: given, read from its file, or the ideal pinhole's."""
    from skygraph.frontend.vehicle_pose import PerimeterLaw

    if request.perimeter_law is None:
        return PerimeterLaw.pinhole(camera, vehicle.marker_size_m)
    if isinstance(request.perimeter_law, tuple):
        return request.given_perimeter_law()
    return read_perimeter_law(request.perimeter_law)


def marker_detector(request: ParkRequest, vehicle, camera):
    """The roof marker's detector: vehicle.yaml's dictionary, detector.yaml's settings."""
    from skygraph.config.detector import load_detector_config
    from skygraph.frontend.markers import DetectorConfig, MarkerDetector

    params = request.detector_params
    overrides = {} if params is None else load_detector_config(params)
    try:
        detector = MarkerDetector(DetectorConfig(vehicle.dictionary, overrides, request.detector_backend,
                                                 request.vehicle.parent), camera)
    except ValueError as exc:
        raise ConfigError(params or request.vehicle, str(exc)) from None
    if detector.ignored_overrides:
        warn(f"{params}: the apriltag backend ignores {', '.join(detector.ignored_overrides)}")
    return detector


def run_park(request: ParkRequest) -> ParkOutcome:
    """Map the flight's spots and measure the car-to-spot distances, and write the outputs in
    `request.out` (skygraph park's files). Raises SkygraphError (or
    skygraph.datasets.errors.DataFileError) naming the file on bad input, before the video is
    read when it can. Ctrl-C and SIGTERM end the run with what it read (`partial`); before
    the roof marker was seen, or a second one, they raise KeyboardInterrupt."""
    with sigterm_as_interrupt(), collect_warnings() as warnings:
        return _checked_park(request, warnings)


def _checked_park(request: ParkRequest, warnings: list[str]) -> ParkOutcome:
    from skygraph.config import load_camera, load_vehicle
    from skygraph.datasets.video import probe_video
    from skygraph.frontend.spot_tracking import TrackerConfig
    from skygraph.parking.park import ParkOptions

    if request.out.exists() and not request.out.is_dir():
        raise InputError(request.out, "exists and is not a directory")
    camera = load_camera(request.camera)
    vehicle = load_vehicle(request.vehicle)
    law = perimeter_law_of(request, camera, vehicle)
    video = probe_video(request.video)
    if (camera.width_px, camera.height_px) != (video.width_px, video.height_px):
        raise ConfigError(request.camera, f"image size {camera.width_px}x{camera.height_px} does not match the "
                                          f"video's {video.width_px}x{video.height_px} ({request.video}); calibrate "
                                          "at the video's resolution")
    detector = marker_detector(request, vehicle, camera)
    try:
        options = ParkOptions(method=request.method, geometry=request.spot_geometry(),
                              tracker=TrackerConfig(method=request.tracker),
                              working_width_px=request.working_width_px, law=law)
    except ValueError as exc:
        raise ConfigError("--spot-size", str(exc)) from None
    return _park(request, camera, vehicle, law, video, detector, options, warnings)


def _park(request: ParkRequest, camera, vehicle, law, video, detector, options, warnings: list[str]) -> ParkOutcome:
    from skygraph.datasets.video import VideoDamage, iter_frames
    from skygraph.logs.base import ImageSpool
    from skygraph.logs.park import ParkLog, log_park
    from skygraph.outputs import StagedOutputs
    from skygraph.parking.park import park_frames, solve_park, summary, write_outputs, write_summary
    from skygraph.report.park import write_park_report
    from skygraph.timing import Stopwatch

    sources = {"video": str(request.video), "camera": str(request.camera), "vehicle": str(request.vehicle)}
    max_frames = request.max_frames
    total = video.frame_count if max_frames is None else min(max_frames, video.frame_count or max_frames)
    request.out.mkdir(parents=True, exist_ok=True)
    log_settings = request.log_settings()
    # The outputs are staged and replace DIR's as one set (as track's): a rerun stopped
    # anywhere leaves DIR holding one consistent run.
    with StagedOutputs(request.out) as staged:
        staging = staged.directory
        log_interrupted = False
        damage = VideoDamage(request.video)
        with ImageSpool(camera, log_settings, video.fps, directory=request.out) as spool:
            run = park_frames(iter_frames(request.video, stop=max_frames, damage=damage), detector, camera, vehicle,
                              options, video.fps, total, spool)
            for line in damage.messages():
                warn(line)
            if not run.records:
                if run.partial:
                    raise KeyboardInterrupt
                raise InputError(request.video, f"roof marker {vehicle.marker_id} ({vehicle.dictionary}) not found in "
                                                f"any of the {run.frames_read} frames read: check vehicle.yaml's "
                                                "dictionary and marker_id")
            if run.skipped_before_marker:
                warn(f"the roof marker first shows in frame {run.records[0].frame}: the {run.skipped_before_marker} "
                     "frames before it are left out, and the map frame starts there")
            if spool.failed:
                warn(f"JPEG encoding failed for {spool.failed} frames: run.mcap has no image of them")
            no_marker = sum(r.scale is None for r in run.records)
            if no_marker:
                warn(f"roof marker not found in {no_marker} frames after the first: the car is not placed in them")
            solution, solve_time = solve_park(run, camera, vehicle, options)
            if solution.fallback_reason:
                warn(f"--method {solution.requested}: {solution.fallback_reason}")
            write_outputs(staging, solution)
            log_clock = Stopwatch()
            run_config = {"options": options_record(options, law), "sources": sources,
                          **({"fallback": solution.fallback_reason} if solution.fallback_reason else {})}
            attachments = {"camera.yaml": request.camera.read_bytes(), "vehicle.yaml": request.vehicle.read_bytes()}
            try:
                with ParkLog(staging / "run.mcap", camera, vehicle, solution.label, video.fps, log_settings,
                             run_config, attachments) as log:
                    log_park(log, run.records, solution, spool, partial=run.partial)
            except KeyboardInterrupt:
                log_interrupted = True  # the CSVs are whole; run.mcap is finished and says it was cut short
            log_time = log_clock.read()
        timings = {"pass1": run.timing, "solve": solve_time, "log": log_time}
        record = summary(run, solution, options, timings, sources, law)
        if log_interrupted:
            record["log_interrupted"] = True
        if damage.undecodable or damage.missing_at_end:
            record["video_damage"] = {"corrupt_frames_skipped": list(damage.undecodable),
                                      "frames_missing_at_end": damage.missing_at_end,
                                      "frames_claimed": damage.claimed_frames}
        write_summary(staging, record)
        moved = staged.commit(PARK_OUTPUTS)
        report = write_park_report(request.out, vehicle=vehicle)
    written = tuple(request.out / name for name in moved) + (Path(report),)
    return ParkOutcome(request, written, record, solution.label, timings, run.partial or log_interrupted,
                       tuple(warnings), Path(report))


def options_record(options, law) -> dict:
    """The options of a run as run.mcap's run configuration records them."""
    return {"method": options.method, "tracker": options.tracker.method, "spot_size_m": [options.geometry.width_m,
            options.geometry.depth_m], "working_width_px": options.working_width_px,
            "perimeter_law": {"a": law.a, "b": law.b, "r2": law.r2, "source": law.source},
            "preprocess": asdict(options.preprocess)}
