"""`run_park`: a `ParkRequest` in, the contract's files in DIR and a `ParkOutcome` out.

The orchestration of `skygraph park`: check and read the inputs (naming the
file that is wrong), stream the video once (skygraph.parking.park.park_frames),
solve (solve_park), then write spots.csv, vehicle.csv, distances.csv, run.mcap,
summary.json and report.html. DIR is a skygraph.rundir.RunFolder (refused when it
holds an input or another command's files, locked, its manifest kept), and pass 1
is written into it as it goes (skygraph.parking.journal: run.mcap and the scale
method's CSVs, marked partial), so a run stopped at any moment, even by SIGKILL,
leaves the frames it read.

Ctrl-C (or SIGTERM) during the video, the solve or the log ends the run with what
it has: the files are written, each marked partial, summary.json says `partial`,
and the outcome's `partial` is True. Ctrl-C before the roof marker was ever seen
raises KeyboardInterrupt, with DIR's manifest saying partial.
"""

from __future__ import annotations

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
    """Every file the run wrote in the output directory (manifest.json too), report.html last."""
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
    report: Path | None
    """DIR/report.html; None when a Ctrl-C while run.mcap was written stopped the run before it."""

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
    from skygraph.config.files import load_json_mapping

    data = load_json_mapping(path)
    try:
        return PerimeterLaw(float(data["a"]), float(data["b"]), data.get("r2"), str(path))
    except KeyError as exc:
        raise ConfigError(path, f"expected JSON with numbers a and b (scripts/fit_perimeter_law.py), missing "
                                f"{exc}") from None
    except (ValueError, TypeError):
        # The values are not quoted: the file may be anyone's.
        raise ConfigError(path, "expected JSON with numbers a and b (scripts/fit_perimeter_law.py), got a or b "
                                "that is not a number") from None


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
    import os

    from skygraph.datasets.video import VideoDamage, iter_frames
    from skygraph.logs.park import ParkLog, log_park
    from skygraph.outputs import temporary_name
    from skygraph.parking.journal import ParkJournal
    from skygraph.parking.park import park_frames, solve_park, summary, write_outputs, write_summary
    from skygraph.report.park import write_park_report
    from skygraph.rundir import MANIFEST, RUNNING_REASON, RunFolder, held_interrupts
    from skygraph.timing import Stopwatch

    sources = {"video": str(request.video), "camera": str(request.camera), "vehicle": str(request.vehicle)}
    inputs = {"video": request.video, "camera.yaml": request.camera, "vehicle.yaml": request.vehicle,
              "detector settings (--params)": request.detector_params,
              "perimeter law (--perimeter-law)": request.perimeter_law if isinstance(request.perimeter_law, Path)
              else None}
    max_frames = request.max_frames
    total = video.frame_count if max_frames is None else min(max_frames, video.frame_count or max_frames)
    log_settings = request.log_settings()
    run_config = {"options": options_record(options, law), "sources": sources}
    attachments = {"camera.yaml": request.camera.read_bytes(), "vehicle.yaml": request.vehicle.read_bytes()}
    # A previous run's metrics.json (skygraph evaluate's) scored files this run replaces.
    with RunFolder(request.out, "park", inputs, (*PARK_OUTPUTS, "metrics.json")) as folder:
        write_summary(request.out, {"partial": True, "state": "pass 1: reading the video",
                                    "reason": RUNNING_REASON})
        folder.wrote("summary.json", partial=True)
        damage = VideoDamage(request.video)
        journal = ParkJournal(folder, camera, vehicle, log_settings, video.fps, run_config, attachments)
        run = None
        try:
            run = park_frames(iter_frames(request.video, stop=max_frames, damage=damage), detector, camera, vehicle,
                              options, video.fps, total, journal)
        finally:
            journal.close(interrupted=run is None or run.partial)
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
        if journal.failed:
            warn(f"JPEG encoding failed for {journal.failed} frames: run.mcap has no image of them")
        no_marker = sum(r.scale is None for r in run.records)
        if no_marker:
            warn(f"roof marker not found in {no_marker} frames after the first: the car is not placed in them")
        solution, solve_time = solve_park(run, camera, vehicle, options)
        if solution.fallback_reason:
            warn(f"--method {solution.requested}: {solution.fallback_reason}")
        partial = run.partial or solution.interrupted
        note = _partial_note(run, solution) if partial else ""
        with held_interrupts():  # the CSVs of one solution, never some of them
            write_outputs(request.out, solution)
            folder.wrote_present(("spots.csv", "vehicle.csv", "distances.csv"), partial, note)
        log_clock = Stopwatch()
        if solution.fallback_reason:
            run_config = {**run_config, "fallback": solution.fallback_reason}
        final = folder.path("run.mcap")
        temporary = temporary_name(final)
        log_interrupted = False
        try:
            with journal.logged_images() as images:
                try:
                    with ParkLog(temporary, camera, vehicle, solution.label, video.fps, log_settings, run_config,
                                 attachments) as log:
                        log_park(log, run.records, solution, images, partial=partial,
                                 reason=note or "interrupted")
                except KeyboardInterrupt:
                    log_interrupted = True  # the CSVs are whole; run.mcap is finished and says it was cut short
            with held_interrupts():
                os.replace(temporary, final)
                folder.wrote("run.mcap", partial or log_interrupted)
        except BaseException:
            temporary.unlink(missing_ok=True)
            raise
        log_time = log_clock.read()
        timings = {"pass1": run.timing, "solve": solve_time, "log": log_time}
        record = summary(run, solution, options, timings, sources, law)
        if partial:
            record["partial"] = True
            record["interrupted"] = "pass 1" if run.partial else "solve"
        if log_interrupted:
            record["log_interrupted"] = True
        if damage.undecodable or damage.missing_at_end:
            record["video_damage"] = {"corrupt_frames_skipped": list(damage.undecodable),
                                      "frames_missing_at_end": damage.missing_at_end,
                                      "frames_claimed": damage.claimed_frames}
        with held_interrupts():
            write_summary(request.out, record)
            folder.wrote("summary.json", partial or log_interrupted)
        report = None
        if not log_interrupted:  # a second Ctrl-C stops now, without the report
            report = Path(write_park_report(request.out, vehicle=vehicle))
            folder.wrote(report.name, partial)
        folder.finish(partial or log_interrupted, note or ("log interrupted" if log_interrupted else ""))
    written = tuple(request.out / name for name in (*folder.files, MANIFEST) if name != "report.html") + (
        (report,) if report is not None else ())
    return ParkOutcome(request, written, record, solution.label, timings, partial or log_interrupted,
                       tuple(warnings), report)


def _partial_note(run, solution) -> str:
    if run.partial:
        return f"interrupted after {len(run.records)} frames of the video; {solution.label} estimates of those"
    return f"interrupted during the {solution.requested} solve: the scale method's estimates of every frame"


def options_record(options, law) -> dict:
    """The options of a run as run.mcap's run configuration records them."""
    return {"method": options.method, "tracker": options.tracker.method, "spot_size_m": [options.geometry.width_m,
            options.geometry.depth_m], "working_width_px": options.working_width_px,
            "perimeter_law": {"a": law.a, "b": law.b, "r2": law.r2, "source": law.source},
            "preprocess": asdict(options.preprocess)}
