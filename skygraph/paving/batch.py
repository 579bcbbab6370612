"""`skygraph batch`: many flights through the track pipeline, on a local process pool or a Dask cluster.

1. `prepare_flight` turns a flight directory (video, camera.yaml, site.yaml and an
   optional flight.yaml, skygraph.config.flight) into a `FlightJob`: the flight's
   `TrackRequest`, absolute paths only, the batch-wide track options overridden
   by flight.yaml's option by option. A job is plain data, so it pickles to a
   pool process or a Dask worker.
2. `run_flight` (in a worker) runs `run_track` on it, with the flight's warnings
   and closing lines in DIR/<flight>/track.log, and returns a `FlightResult`
   whatever happens: a bad flight is data, never an exception.
3. `local_results` and `dask_results` yield the results as flights finish;
   `run_batch` runs a whole `BatchRequest` on one of them and keeps
   DIR/batch.json up to date as results come.
"""

from __future__ import annotations

import os
import socket
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

from skygraph.config.flight import load_flight_spec
from skygraph.errors import InputError, SkygraphError, collect_warnings, route_warnings
from skygraph.paving.request import LAYOUT_FIELDS, TrackRequest
from skygraph.rundir import RunFolder
from skygraph.timing import Stopwatch

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mts", ".ts")
LOG_FILE = "track.log"
RECORD_FILE = "batch.json"
#: TrackRequest fields that name one flight's files or clock: given per flight in flight.yaml, not batch-wide.
PER_FLIGHT_FIELDS = ("gps", "telemetry", "video_start_utc_ns", "log_start_time_ns")


@dataclass(frozen=True)
class BatchRequest:
    """One `skygraph batch` run: the flights, where their outputs go, where they run."""

    flights: tuple[Path, ...]
    """Flight directories, each tracked into out/<flight name>/."""
    out: Path
    """Output directory: a directory per flight and batch.json (created if missing)."""
    track: Mapping[str, Any] = field(default_factory=dict)
    """TrackRequest field -> value for every flight (flight.yaml's track options override them);
    neither the layout fields (video, camera, site, out) nor the per-flight ones (PER_FLIGHT_FIELDS)."""
    camera: Path | None = None
    """camera.yaml of the flights without their own."""
    site: Path | None = None
    """site.yaml of the flights without their own."""
    workers: int | None = None
    """Local worker processes, one flight each at a time; None: the CPUs available, at most one per flight."""
    scheduler: str | None = None
    """A Dask distributed scheduler's address (tcp://HOST:8786) to run the flights on instead of a local pool."""
    connect_timeout_s: float = 20.0
    """With `scheduler`: seconds to wait for it."""

    def __post_init__(self):
        object.__setattr__(self, "flights", tuple(Path(f) for f in self.flights))
        object.__setattr__(self, "out", Path(self.out))
        for name in ("camera", "site"):
            if isinstance(getattr(self, name), str):
                object.__setattr__(self, name, Path(getattr(self, name)))
        if self.workers is not None and self.scheduler:
            raise InputError("--workers", "expected either --workers (the local pool) or --scheduler (the Dask "
                                          "cluster's own workers), got both")
        if self.workers is not None and self.workers < 1:
            raise InputError("--workers", f"expected a positive number of processes, got {self.workers}")
        if not self.connect_timeout_s > 0:
            raise InputError("--connect-timeout", f"expected a positive number of seconds, got "
                                                  f"{self.connect_timeout_s:g}")
        allowed = {f.name for f in fields(TrackRequest)} - set(LAYOUT_FIELDS) - set(PER_FLIGHT_FIELDS)
        unknown = sorted(set(self.track) - allowed)
        if unknown:
            raise InputError(None, f"batch track options: expected TrackRequest fields for every flight "
                                   f"({', '.join(sorted(allowed))}), got {unknown[0]!r}")
        object.__setattr__(self, "track", dict(self.track))

    def worker_count(self) -> int:
        """The local pool's size: --workers, else the CPUs this process may use, at most one per flight."""
        flights = len(self.flights)
        if self.workers is not None:
            return min(self.workers, max(flights, 1))
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        return max(1, min(cpus, flights))


@dataclass(frozen=True)
class FlightJob:
    name: str
    """The flight's name: its output directory under --out."""
    flight_dir: str
    """Absolute path of the flight directory."""
    out_dir: str
    """Absolute path of DIR/<name>."""
    request: TrackRequest
    """The flight's track run, absolute paths only."""

    @property
    def track_argv(self) -> tuple[str, ...]:
        """`skygraph track` arguments that redo this flight alone (for display)."""
        return tuple(self.request.command_line())


@dataclass(frozen=True)
class FlightResult:
    name: str
    flight_dir: str
    status: str
    """ok, failed or interrupted."""
    wall_s: float = 0.0
    cpu_s: float = 0.0
    """CPU time of the worker process (all its threads) while the flight ran."""
    cpu_shared: bool = False
    """True when another flight ran in the same worker process meanwhile, so cpu_s counts both."""
    error_file: str | None = None
    error: str | None = None
    """What is wrong, in one line; with error_file it reads `FILE: what is wrong`."""
    warnings: tuple[str, ...] = ()
    track_argv: tuple[str, ...] = ()
    out_dir: str | None = None
    worker: str | None = None
    """host:pid of the process that ran the flight."""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def error_line(self) -> str:
        return f"{self.error_file}: {self.error}" if self.error_file else str(self.error)

    def record(self) -> dict:
        record = asdict(self)
        record.update(wall_s=round(self.wall_s, 3), cpu_s=round(self.cpu_s, 3), warnings=list(self.warnings),
                      track_argv=list(self.track_argv), log=None if self.out_dir is None else
                      str(Path(self.out_dir) / LOG_FILE))
        return record


@dataclass(frozen=True)
class BatchOutcome:
    """How a batch went."""

    names: tuple[str, ...]
    """Every flight's name, in the order given."""
    results: Mapping[str, FlightResult]
    """name -> the flight's result; a flight an interruption kept from running has none."""
    record: Path
    """DIR/batch.json."""
    wall_s: float
    interrupted: bool
    """True when Ctrl-C or SIGTERM stopped the batch (batch.json says which flights finished)."""

    @property
    def failed(self) -> list[FlightResult]:
        """The flights that did not succeed, in the order given."""
        return [self.results[n] for n in self.names if n in self.results and not self.results[n].ok]


# --- flights to jobs ---------------------------------------------------------------------------------------------

def flight_name(flight_dir: Path) -> str:
    """The name a flight's outputs go under: flight.yaml's `name`, else the directory's name."""
    return load_flight_spec(flight_dir).name or flight_dir.resolve().name


def prepare_flight(flight_dir: Path, out: Path, track: Mapping[str, Any] | None = None,
                   camera: Path | None = None, site: Path | None = None) -> FlightJob:
    """The job of one flight directory. `track`: TrackRequest field -> value of the batch-wide
    options, which flight.yaml's `track` overrides option by option (its null: track's
    default); `camera`, `site`: the batch's files for flights without their own. Raises
    ConfigError/InputError naming the file, or the option that does not go with the others."""
    flight_dir = flight_dir.resolve()
    spec = load_flight_spec(flight_dir)
    name = spec.name or flight_dir.name
    video = spec.video or _find_video(flight_dir)
    out_dir = (out / name).resolve()
    options = dict(track or {})
    for key, value in spec.track.items():
        if value is None:
            options.pop(key, None)
        else:
            options[key] = value
    request = TrackRequest(video=video, camera=spec.camera or _own_file(flight_dir, "camera", camera),
                           site=spec.site or _own_file(flight_dir, "site", site), out=out_dir, **options)
    return FlightJob(name, str(flight_dir), str(out_dir), request)


def _own_file(flight_dir: Path, key: str, fallback: Path | None) -> Path:
    """DIR/<key>.yaml, else the batch's fallback."""
    own = flight_dir / f"{key}.yaml"
    if own.exists() or fallback is None:
        return own  # a missing one is reported by track, with its path
    return fallback.resolve()


def _find_video(flight_dir: Path) -> Path:
    videos = sorted(p for p in flight_dir.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
    if len(videos) == 1:
        return videos[0]
    found = "none" if not videos else ", ".join(p.name for p in videos)
    raise InputError(flight_dir, f"expected one video file ({', '.join(VIDEO_SUFFIXES)}) or flight.yaml's "
                                 f"video: NAME, found {found}")


# --- the whole batch ---------------------------------------------------------------------------------------------

def run_batch(request: BatchRequest, on_start: Callable[[int, str], None] | None = None,
              on_result: Callable[[FlightResult], None] | None = None) -> BatchOutcome:
    """Track every flight of `request` and keep DIR/batch.json up to date as they finish.
    Raises SkygraphError before any flight starts for a bad batch (a missing flight
    directory, one given twice, two flights of one name, no scheduler); a bad flight is
    a failed result, and the others go on. `on_start(flights, where)` is called once the
    flights are ready to run; `on_result` with each result as it comes (the flights that
    failed to prepare first). Ctrl-C ends the batch with the results so far
    (`interrupted`)."""
    clock = Stopwatch()
    _check_files(request)
    names, jobs, results = _prepare(request)
    client = connect(request.scheduler, request.connect_timeout_s) if request.scheduler else None
    # DIR itself holds batch.json; each flight's folder in it is its own track run's.
    inputs = {f"flight {name}": path for name, path in zip(names, request.flights)}
    with RunFolder(request.out, "batch", {**inputs, "camera.yaml": request.camera, "site.yaml": request.site},
                   (RECORD_FILE,)) as folder:
        workers = request.worker_count()
        interrupted = False
        try:
            if on_start is not None:
                on_start(len(names), request.scheduler or f"a local pool of {workers}")
            for result in results.values():
                if on_result is not None:
                    on_result(result)
            stream = dask_results(client, jobs) if client else local_results(jobs, workers)
            for result in stream:
                results[result.name] = result
                if on_result is not None:
                    on_result(result)
                write_record(request, names, results, clock.read().wall_s)  # a long batch shows its state as it goes
                folder.wrote(RECORD_FILE, partial=True)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if client is not None:
                client.close()
        wall_s = clock.read().wall_s
        path = write_record(request, names, results, wall_s)
        folder.wrote(RECORD_FILE, partial=interrupted)
        folder.finish(partial=interrupted, reason="interrupted" if interrupted else "")
    return BatchOutcome(tuple(names), results, path, wall_s, interrupted)


def _check_files(request: BatchRequest) -> None:
    if request.out.exists() and not request.out.is_dir():
        raise InputError(request.out, "exists and is not a directory")
    for path in (request.camera, request.site):
        if path is not None and not path.is_file():
            raise InputError(path, "no such file" if not path.exists() else "not a file")
    for flight in request.flights:
        if not flight.exists():
            raise InputError(flight, "no such flight directory")
        if not flight.is_dir():
            raise InputError(flight, "expected a flight directory (video, camera.yaml, site.yaml), got a file")
    seen: dict[Path, Path] = {}
    for flight in request.flights:
        if flight.resolve() in seen:
            raise InputError(flight, f"given twice (also as {seen[flight.resolve()]})")
        seen[flight.resolve()] = flight


def _prepare(request: BatchRequest) -> tuple[list[str], list[FlightJob], dict[str, FlightResult]]:
    """(flight names in the order given, the jobs to run, {name: FlightResult} of the flights
    that failed already: no video, a bad flight.yaml). InputError when two flights share a name."""
    results: dict[str, FlightResult] = {}
    jobs = []
    names: dict[str, Path] = {}
    for flight in request.flights:
        try:
            name = flight_name(flight)
            failure = None
        except SkygraphError as exc:
            name, failure = flight.resolve().name, exc
        if name in names:
            raise InputError(flight, f"two flights named {name!r} ({names[name]} and {flight}): their outputs "
                                     f"would share {request.out / name}; give one a name in its flight.yaml")
        names[name] = flight
        if failure is None:
            try:
                jobs.append(prepare_flight(flight, request.out, request.track, request.camera, request.site))
            except SkygraphError as exc:
                failure = exc
        if failure is not None:
            results[name] = FlightResult(name, str(flight.resolve()), "failed", error_file=failure.source,
                                         error=" ".join(failure.message.split()))
    return list(names), jobs, results


def write_record(request: BatchRequest, names: Sequence[str], results: Mapping[str, FlightResult],
                 wall_s: float) -> Path:
    """DIR/batch.json: every flight's status (in the order given), times, errors and command."""
    from skygraph import __version__
    from skygraph.outputs import write_json

    flights = [results[n].record() if n in results else {"name": n, "status": "not run"} for n in names]
    counts: dict[str, int] = {}
    for flight in flights:
        counts[flight["status"]] = counts.get(flight["status"], 0) + 1
    record = {
        "skygraph": __version__,
        "scheduler": request.scheduler or "local",
        "workers": None if request.scheduler else request.worker_count(),
        "counts": counts,
        "wall_s": round(wall_s, 3),
        "cpu_s": round(sum(f.get("cpu_s", 0.0) for f in flights), 3),
        "cpu_s_note": "sum of the flights' worker-process CPU times (each flight's cpu_shared says whether it "
                      "shared its process with another flight, whose CPU it then counts too)",
        "flights": flights,
    }
    path = request.out / RECORD_FILE
    write_json(path, record)
    return path


# --- in the worker -----------------------------------------------------------------------------------------------

_active_lock = threading.Lock()
#: thread id of each flight running in this process -> whether another flight ran beside it.
_active: dict[int, bool] = {}


_in_pool_worker = False
#: The batch's process, as a pool process saw it at its start.
_pool_parent: int | None = None


def _pool_worker_init() -> None:
    """An idle pool process ignores Ctrl-C (the parent cancels what has not started); run_flight
    takes it again while a flight runs, so that flight ends as track does, with what it read."""
    global _in_pool_worker
    import signal

    _in_pool_worker = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _pool_sigterm)  # not the CLI's handler, inherited through fork
    _end_with_parent()


def _pool_sigterm(signum, frame) -> None:
    """SIGTERM in a pool process: a flight running here ends as a stopped track run does
    (KeyboardInterrupt, its outputs marked partial); an idle process just ends, quietly."""
    # No lock: the handler runs in the thread that may hold it; a dict's truth is read whole.
    if _active:
        raise KeyboardInterrupt
    os._exit(1)


def _end_with_parent() -> None:
    """SIGTERM to this pool process when the batch's process dies, however it dies (a
    SIGKILL, the OOM killer): the flight in hand then ends as a stopped track run does,
    with its outputs marked partial, instead of running on unowned. Linux only (prctl);
    elsewhere nothing."""
    import ctypes
    import signal

    global _pool_parent
    parent = _pool_parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the request was made
        os.kill(os.getpid(), signal.SIGTERM)


def _begin_flight(thread: int) -> None:
    with _active_lock:
        for other in _active:
            _active[other] = True
        _active[thread] = bool(_active)


def _end_flight(thread: int) -> bool:
    """Whether the flight of `thread` shared its process with another (so its process CPU time counts both)."""
    with _active_lock:
        return _active.pop(thread)


def run_flight(job: FlightJob) -> FlightResult:
    """Track one flight in this process (run_track on the job's request); never raises for
    the flight's own trouble: SkygraphError and DataFileError give status failed with their
    file, any other exception too with its type (and the traceback in DIR/<flight>/track.log).
    The flight's warnings go to its track.log only (flights share a Dask worker's process)."""
    from skygraph.datasets.errors import DataFileError
    # Imported here: the parent process only schedules; the pipeline (OpenCV, GTSAM) loads in the workers.
    from skygraph.paving.run import run_track

    base = dict(name=job.name, flight_dir=job.flight_dir, track_argv=job.track_argv, out_dir=job.out_dir,
                worker=f"{socket.gethostname()}:{os.getpid()}")
    log_path = Path(job.out_dir) / LOG_FILE
    try:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "w", encoding="utf-8")
    except OSError as exc:
        return FlightResult(status="failed", error_file=job.out_dir,
                            error=f"cannot write the outputs: {exc.strerror or exc}", **base)
    if _in_pool_worker:
        import signal

        signal.signal(signal.SIGINT, signal.default_int_handler)
    thread = threading.get_ident()
    _begin_flight(thread)
    status, error_file, error = "ok", None, None
    warnings: list[str] = []
    clock = Stopwatch()
    try:
        print("skygraph track " + " ".join(job.track_argv), file=log, flush=True)
        with route_warnings(log), collect_warnings() as warnings:
            outcome = run_track(job.request, progress=False)  # a flight's log shows no progress bars
        for line in outcome.closing_lines():
            print(line, file=log)
        if outcome.partial:
            status, error = "interrupted", "interrupted (its outputs hold the frames read until then)"
    except (SkygraphError, DataFileError) as exc:
        status, error_file, error = "failed", exc.source, " ".join(exc.message.split())
    except KeyboardInterrupt:
        status, error = "interrupted", "interrupted (its outputs hold the frames read until then)"
    except Exception as exc:  # a bug: the other flights go on, and the traceback is kept for the report
        traceback.print_exc(file=log)
        status, error_file, error = "failed", job.flight_dir, f"internal error {type(exc).__name__}: {exc}"
    finally:
        timing = clock.read()
        if _in_pool_worker:
            import signal

            signal.signal(signal.SIGINT, signal.SIG_IGN)
        shared = _end_flight(thread)
        if error is not None:
            print(f"skygraph: error: {error_file + ': ' if error_file else ''}{error}", file=log)
        log.close()
        if _in_pool_worker and _pool_parent is not None and os.getppid() != _pool_parent:
            os._exit(1)  # the batch died (its outputs are written): nobody is left to take the result
    return FlightResult(status=status, wall_s=timing.wall_s, cpu_s=timing.cpu_s, cpu_shared=shared,
                        error_file=error_file, error=error, warnings=_first(warnings, log_path), **base)


def _first(warnings: Sequence[str], log_path: Path, keep: int = 20) -> tuple[str, ...]:
    """The flight's warnings: the first `keep`, then how many more."""
    if len(warnings) > keep:
        return tuple(warnings[:keep]) + (f"... and {len(warnings) - keep} more in {log_path}",)
    return tuple(warnings)


def failed_result(job: FlightJob, error: str) -> FlightResult:
    """The result of a flight whose worker never reported (it died, or the cluster lost it)."""
    return FlightResult(job.name, job.flight_dir, "failed", error_file=job.flight_dir, error=error,
                        track_argv=job.track_argv, out_dir=job.out_dir)


# --- schedulers: results as flights finish ----------------------------------------------------------------------

def local_results(jobs: Sequence[FlightJob], workers: int) -> Iterator[FlightResult]:
    """Every job on a pool of `workers` fresh processes (spawned, not forked: the parent has threads).
    A flight is handed out only when a process is free, so on Ctrl-C none is left queued: the running
    ones (interrupted by the same Ctrl-C from the terminal) are still reported, the rest never start,
    then KeyboardInterrupt goes on."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    def result(future, job: FlightJob) -> FlightResult:
        try:
            return future.result()
        except BrokenProcessPool:
            return failed_result(job, "a worker process died (out of memory, or a crash in a native library) "
                                      "while this flight or one beside it was running")
        except KeyboardInterrupt:  # the flight's Ctrl-C came outside its run: nothing of it is whole
            return failed_result(job, "interrupted before its outputs were written")

    def new_pool() -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_pool_worker_init)

    pool = new_pool()
    waiting = list(reversed(jobs))
    running: dict = {}

    def finished():
        done, _ = wait(running, return_when=FIRST_COMPLETED)
        return [(future, running.pop(future)) for future in done]

    try:
        try:
            while waiting or running:
                while waiting and len(running) < workers:
                    try:
                        future = pool.submit(run_flight, waiting[-1])
                    except BrokenProcessPool:
                        # A dead process breaks its whole pool: its running flights are reported
                        # failed, and the flights still waiting get a new pool.
                        if running:
                            break
                        pool.shutdown(wait=True)  # its processes are gone; this frees its queues
                        pool = new_pool()
                        continue
                    running[future] = waiting.pop()
                for future, job in finished():
                    yield result(future, job)
        except KeyboardInterrupt:
            waiting.clear()
            while running:
                for future, job in finished():
                    yield result(future, job)
            raise
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def connect(address: str, timeout_s: float):
    """A Dask distributed Client of the scheduler at `address`; InputError when there is none."""
    from distributed import Client
    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port

    try:
        scheme, location = parse_address(address)
        if scheme in ("tcp", "tls"):
            parse_host_port(location)  # the port too, before a Client is half made of a bad address
    except ValueError as exc:
        raise InputError("--scheduler", f"expected a Dask scheduler address such as tcp://HOST:8786, got "
                                        f"{address!r} ({exc})") from None
    try:
        return Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError("--scheduler", f"cannot reach a Dask scheduler at {address!r}: "
                                        f"{' '.join(str(exc).split()) or type(exc).__name__}") from None


def dask_results(client, jobs: Sequence[FlightJob]) -> Iterator[FlightResult]:
    """Every job on the Dask cluster of `client` (closed at the end); its workers need skygraph
    installed and the flights' paths visible (a shared file system)."""
    from distributed import as_completed

    try:
        # pure=False: a flight run twice is two runs (its outputs may have been removed meanwhile).
        futures = client.map(run_flight, list(jobs), pure=False, key=[f"skygraph-batch-{j.name}-{time.time_ns()}"
                                                                       for j in jobs])
        by_key = {f.key: job for f, job in zip(futures, jobs)}
        for future in as_completed(futures, loop=client.loop):
            try:
                yield future.result()
            except Exception as exc:  # KilledWorker and the like: the cluster lost the flight
                yield failed_result(by_key[future.key], f"the Dask cluster could not run it: "
                                                        f"{type(exc).__name__}: {exc}")
    finally:
        client.close()
