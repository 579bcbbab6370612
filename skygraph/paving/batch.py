"""`skygraph batch`: many flights through the track pipeline, on a local process pool or a Dask cluster.

1. `prepare_flight` turns a flight directory (video, camera.yaml, site.yaml and an
   optional flight.yaml) into a `FlightJob`: the exact `skygraph track` command
   line of that flight, absolute paths only, checked by track's own parser. A
   job is plain data, so it pickles to a pool process or a Dask worker, and
   batch.json can show the user the command that reproduces the flight.
2. `run_flight` (in a worker) runs `skygraph.cli.track.run` on it in-process,
   with the flight's stderr in DIR/<flight>/track.log, and returns a
   `FlightResult` whatever happens: a bad flight is data, never an exception.
3. `local_results` and `dask_results` yield the results as flights finish.
"""

from __future__ import annotations

import argparse
import datetime
import io
import os
import socket
import sys
import threading
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Sequence

from skygraph.errors import ConfigError, InputError, SkygraphError

FLIGHT_FILE = "flight.yaml"
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".mts", ".ts")
LOG_FILE = "track.log"
#: track options that name one flight's files or clock: given per flight in flight.yaml, not batch-wide.
PER_FLIGHT_DESTS = ("gps", "telemetry", "video_start", "log_start_time")
#: track arguments batch sets itself from the flight's layout and --out.
LAYOUT_DESTS = ("video", "camera", "site", "out")
_FLIGHT_KEYS = ("name", "video", "camera", "site", "track")


class _TrackParser(argparse.ArgumentParser):
    """track's parser, raising instead of exiting: a bad flight.yaml must not end the batch."""

    def error(self, message: str):
        raise ValueError(message)


def track_parser() -> argparse.ArgumentParser:
    from skygraph.cli import track as cmd_track

    parser = _TrackParser(prog="skygraph track", add_help=False)
    cmd_track.add_arguments(parser)
    return parser


def batch_wide_actions(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """track's options that may be given once for every flight."""
    skip = set(PER_FLIGHT_DESTS) | set(LAYOUT_DESTS) | {"help"}
    # argparse's own `parents=` copies actions this way; there is no public accessor.
    return [a for a in parser._actions if a.dest not in skip]


def _long_option(action: argparse.Action) -> str:
    return max(action.option_strings, key=len)


def _tokens(action: argparse.Action, value) -> list[str]:
    """The command-line tokens that give `action` the parsed `value` ([] for its default)."""
    if value is None or value == action.default:
        return []
    option = _long_option(action)
    if action.nargs == 0:
        return [option]
    if isinstance(value, list):
        return [token for item in value for token in (option, str(item))]
    return [option, os.path.abspath(value) if isinstance(value, Path) else str(value)]


def batch_wide_tokens(args: argparse.Namespace, actions: Sequence[argparse.Action]) -> dict[str, list[str]]:
    """dest -> tokens of every track option the batch command line set (relative paths made absolute)."""
    return {a.dest: t for a in actions if (t := _tokens(a, getattr(args, a.dest, a.default)))}


@dataclass(frozen=True)
class FlightJob:
    name: str
    """The flight's name: its output directory under --out."""
    flight_dir: str
    """Absolute path of the flight directory."""
    out_dir: str
    """Absolute path of DIR/<name>."""
    track_argv: tuple[str, ...]
    """`skygraph track` arguments that process this flight, absolute paths only."""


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


def flight_name(flight_dir: Path) -> str:
    """The name a flight's outputs go under: flight.yaml's `name`, else the directory's name."""
    path = flight_dir / FLIGHT_FILE
    if path.is_file():
        from skygraph.config import load_yaml_mapping

        name = load_yaml_mapping(path).get("name")
        if name is not None:
            if not isinstance(name, str) or not name.strip() or "/" in name or name in (".", ".."):
                raise ConfigError(path, f"name: expected a directory name (no '/'), got {name!r}")
            return name
    return flight_dir.resolve().name


def prepare_flight(flight_dir: Path, out: Path, wide: dict[str, list[str]], camera: Path | None = None,
                   site: Path | None = None) -> FlightJob:
    """The job of one flight directory. `wide`: dest -> tokens of the batch-wide track options,
    which flight.yaml's `track` overrides option by option; `camera`, `site`: the batch's
    files for flights without their own. Raises ConfigError/InputError naming the file."""
    from skygraph.config import load_yaml_mapping

    flight_dir = flight_dir.resolve()
    spec_path = flight_dir / FLIGHT_FILE
    spec = load_yaml_mapping(spec_path) if spec_path.is_file() else {}
    unknown = sorted(set(spec) - set(_FLIGHT_KEYS))
    if unknown:
        raise ConfigError(spec_path, f"unknown key {unknown[0]!r}; expected {', '.join(_FLIGHT_KEYS)}")
    name = flight_name(flight_dir)
    video = _flight_file(spec, spec_path, "video", flight_dir, None) or _find_video(flight_dir)
    camera_path = _flight_file(spec, spec_path, "camera", flight_dir, camera)
    site_path = _flight_file(spec, spec_path, "site", flight_dir, site)
    out_dir = (out / name).resolve()
    parser = track_parser()
    tokens = dict(wide)
    tokens.update(_spec_tokens(spec.get("track"), spec_path, flight_dir, parser))
    argv = [str(video), "--camera", str(camera_path), "--site", str(site_path), "--out", str(out_dir)]
    argv += [token for dest_tokens in tokens.values() for token in dest_tokens]
    try:
        parser.parse_args(argv)
    except ValueError as exc:
        raise ConfigError(spec_path if spec.get("track") else flight_dir, f"track options: {exc}") from None
    return FlightJob(name, str(flight_dir), str(out_dir), tuple(argv))


def _flight_file(spec: dict, spec_path: Path, key: str, flight_dir: Path, fallback: Path | None) -> Path | None:
    """flight.yaml's `key` (relative to the flight), else DIR/<key>.yaml, else the batch's
    fallback; None for the video, whose default is found by _find_video."""
    given = spec.get(key)
    if given is not None:
        if not isinstance(given, str) or not given:
            raise ConfigError(spec_path, f"{key}: expected a file name, got {given!r}")
        return flight_dir / given
    if key == "video":
        return None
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


def _spec_tokens(track, spec_path: Path, flight_dir: Path, parser: argparse.ArgumentParser) -> dict[str, list[str]]:
    """dest -> tokens of flight.yaml's `track` mapping (option names with - or _, paths relative to the flight)."""
    if track is None:
        return {}
    if not isinstance(track, dict):
        raise ConfigError(spec_path, f"track: expected a mapping of skygraph track options, got {track!r}")
    by_option = {_long_option(a): a for a in parser._actions if a.option_strings and a.dest not in LAYOUT_DESTS}
    by_option.pop("--help", None)
    tokens: dict[str, list[str]] = {}
    for key, value in track.items():
        option = "--" + str(key).replace("_", "-")
        action = by_option.get(option)
        if action is None:
            raise ConfigError(spec_path, f"track: unknown option {key!r}; expected one of "
                                         f"{', '.join(o[2:] for o in by_option)}")
        tokens[action.dest] = _spec_value_tokens(action, option, value, spec_path, flight_dir)
    return tokens


def _spec_value_tokens(action: argparse.Action, option: str, value, spec_path: Path, flight_dir: Path) -> list[str]:
    if value is None:
        return []  # track's own default, whatever the batch's command line said
    if action.nargs == 0:
        if not isinstance(value, bool):
            raise ConfigError(spec_path, f"track: {option[2:]}: expected true or false, got {value!r}")
        return [option] if value else []
    if action.dest == "gps":
        # TARGET: FILE pairs (or TARGET=FILE strings), the files relative to the flight.
        pairs = value.items() if isinstance(value, dict) else [str(v).partition("=")[::2] for v in
                                                               (value if isinstance(value, list) else [value])]
        return [t for target, path in pairs for t in (option, f"{target}={flight_dir / str(path)}")]
    if isinstance(value, (list, dict)):
        raise ConfigError(spec_path, f"track: {option[2:]}: expected one value, got {value!r}")
    if isinstance(value, (datetime.date, datetime.datetime)):
        value = value.isoformat()  # YAML reads an unquoted ISO time as a datetime
    if action.type is Path:
        value = flight_dir / str(value)
    return [option, str(value)]


# --- in the worker ---------------------------------------------------------------------------------------------

class _StderrRouter(io.TextIOBase):
    """sys.stderr that sends each thread's writes to that thread's flight log, if it has one:
    Dask workers run several flights in threads of one process."""

    def __init__(self, default):
        self.default = default
        self.local = threading.local()

    def _stream(self):
        return getattr(self.local, "stream", None) or self.default

    def write(self, text: str) -> int:
        return self._stream().write(text)

    def flush(self) -> None:
        self._stream().flush()

    def isatty(self) -> bool:
        return self._stream().isatty()  # a flight's log is no TTY, so its tqdm bars stay quiet

    def writable(self) -> bool:
        return True


_router_lock = threading.Lock()
_active_lock = threading.Lock()
#: thread id of each flight running in this process -> whether another flight ran beside it.
_active: dict[int, bool] = {}


_in_pool_worker = False


def _pool_worker_init() -> None:
    """An idle pool process ignores Ctrl-C (the parent cancels what has not started); run_flight
    takes it again while a flight runs, so that flight ends as track does, with what it read."""
    global _in_pool_worker
    import signal

    _in_pool_worker = True
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _router() -> _StderrRouter:
    with _router_lock:
        if not isinstance(sys.stderr, _StderrRouter):
            sys.stderr = _StderrRouter(sys.stderr)
        return sys.stderr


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
    """Track one flight in this process (`skygraph track` with the job's arguments); never raises
    for the flight's own trouble: SkygraphError and DataFileError give status failed with their file,
    any other exception too with its type (and the traceback in DIR/<flight>/track.log)."""
    from skygraph.datasets.errors import DataFileError
    from skygraph.cli import track as cmd_track
    from skygraph.paving.track import Stopwatch

    base = dict(name=job.name, flight_dir=job.flight_dir, track_argv=job.track_argv, out_dir=job.out_dir,
                worker=f"{socket.gethostname()}:{os.getpid()}")
    log_path = Path(job.out_dir) / LOG_FILE
    try:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log = open(log_path, "w", encoding="utf-8")
    except OSError as exc:
        return FlightResult(status="failed", error_file=job.out_dir,
                            error=f"cannot write the outputs: {exc.strerror or exc}", **base)
    router = _router()
    if _in_pool_worker:
        import signal

        signal.signal(signal.SIGINT, signal.default_int_handler)
    thread = threading.get_ident()
    _begin_flight(thread)
    status, error_file, error = "ok", None, None
    clock = Stopwatch()
    router.local.stream = log
    try:
        print("skygraph track " + " ".join(job.track_argv), file=log, flush=True)
        cmd_track.run(track_parser().parse_args(list(job.track_argv)))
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
        router.local.stream = None
        shared = _end_flight(thread)
        if error is not None:
            print(f"skygraph: error: {error_file + ': ' if error_file else ''}{error}", file=log)
        log.close()
    return FlightResult(status=status, wall_s=timing.wall_s, cpu_s=timing.cpu_s, cpu_shared=shared,
                        error_file=error_file, error=error, warnings=_warnings(log_path), **base)


def _warnings(log_path: Path, keep: int = 20) -> tuple[str, ...]:
    """The flight's `skygraph: warning:` lines (the first `keep`, then how many more)."""
    prefix = "skygraph: warning: "
    lines = [line[len(prefix):].rstrip() for line in log_path.read_text(encoding="utf-8", errors="replace")
             .splitlines() if line.startswith(prefix)]
    if len(lines) > keep:
        lines = lines[:keep] + [f"... and {len(lines) - keep} more in {log_path}"]
    return tuple(lines)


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
