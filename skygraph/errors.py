"""User mistakes as exceptions of our own type, recoverable trouble as warnings.

The CLI turns a `SkygraphError` into one line, `skygraph: error: FILE: what is
wrong`, and a non-zero exit; anything else is a bug and keeps its traceback.
Modules outside `skygraph/` raise `ValueError` on bad input; the pipelines
re-raise it as `InputError` with the file it came from.

`warn` logs recoverable trouble on the `skygraph` logger (standard `logging`).
Where it is printed is the application's choice: the CLI calls
`show_warnings`, which prints each as `skygraph: warning: <message>` on stderr;
`route_warnings` sends one thread's warnings to a stream of their own instead
(batch: a flight's track.log); `collect_warnings` lists one thread's warnings
without changing where they go (a pipeline's outcome counts them).
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
from pathlib import Path
from typing import IO, Iterator


class SkygraphError(Exception):
    """A problem with the user's input, stated so the user can fix it."""

    def __init__(self, source: str | Path | None, message: str):
        self.source = None if source is None else str(source)
        self.message = message
        super().__init__(self.one_line())

    def one_line(self) -> str:
        text = " ".join(self.message.split())
        return f"{self.source}: {text}" if self.source else text


class ConfigError(SkygraphError):
    """A configuration file (camera, site, vehicle, detector) is malformed."""


class InputError(SkygraphError):
    """A data file (video, image, log) is missing, unreadable or inconsistent."""


LOGGER = logging.getLogger("skygraph")
"""Where every skygraph warning is logged (level WARNING, the message in one line)."""

WARNING_PREFIX = "skygraph: warning: "

#: Threads whose warnings `route_warnings` sends to their own stream, kept off stderr.
_routed_threads: set[int] = set()
_routes_lock = threading.Lock()


def warn(message: str) -> None:
    """Recoverable trouble, in one line (runs of whitespace made one space); the run goes on."""
    LOGGER.warning("%s", " ".join(message.split()))


class WarningLines(logging.Handler):
    """Each warning as one line, `skygraph: warning: <message>`, on `stream` (None:
    sys.stderr as it is when the warning comes, so a test's capture sees it). With
    `thread` (an ident), only that thread's warnings; without, every thread's but
    those that `route_warnings` sends elsewhere."""

    def __init__(self, stream: IO[str] | None = None, thread: int | None = None):
        super().__init__(logging.WARNING)
        self.stream = stream
        self.thread = thread

    def filter(self, record: logging.LogRecord) -> bool:
        if self.thread is not None:
            return record.thread == self.thread
        with _routes_lock:
            return record.thread not in _routed_threads

    def emit(self, record: logging.LogRecord) -> None:
        try:
            stream = self.stream or sys.stderr
            stream.write(f"{WARNING_PREFIX}{record.getMessage()}\n")
            stream.flush()
        except Exception:
            self.handleError(record)


def show_warnings() -> None:
    """Print skygraph's warnings on stderr as `skygraph: warning: <message>` (the CLI's
    form), once however often it is called. They no longer propagate to the root
    logger, so an application's own logging set-up does not print them twice."""
    if not any(type(h) is WarningLines and h.thread is None and h.stream is None for h in LOGGER.handlers):
        LOGGER.addHandler(WarningLines())
    LOGGER.propagate = False


@contextlib.contextmanager
def route_warnings(stream: IO[str]) -> Iterator[None]:
    """Within it, the warnings of the calling thread go to `stream` (in the CLI's form)
    and not to stderr: batch runs flights in threads of one process, each with its log."""
    thread = threading.get_ident()
    handler = WarningLines(stream, thread)
    with _routes_lock:
        _routed_threads.add(thread)
    LOGGER.addHandler(handler)
    try:
        yield
    finally:
        LOGGER.removeHandler(handler)
        with _routes_lock:
            _routed_threads.discard(thread)


class _Collector(logging.Filter):
    """Lists one thread's warnings and lets every record through."""

    def __init__(self, thread: int):
        super().__init__()
        self.thread = thread
        self.messages: list[str] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if record.thread == self.thread and record.levelno >= logging.WARNING:
            self.messages.append(record.getMessage())
        return True


@contextlib.contextmanager
def collect_warnings() -> Iterator[list[str]]:
    """The calling thread's warnings while in it, in order, in a list that grows as they
    come; where they are printed does not change. A logger filter, not a handler: it
    does not count as one, so without any handler Python's own last resort still
    prints them."""
    collector = _Collector(threading.get_ident())
    LOGGER.addFilter(collector)
    try:
        yield collector.messages
    finally:
        LOGGER.removeFilter(collector)


class sigterm_as_interrupt:
    """Within it, SIGTERM (a `kill`, a scheduler's stop) takes the Ctrl-C path: a
    KeyboardInterrupt, so a run stops with what it has written, as on Ctrl-C.
    Outside the main thread (where no handler can be set) it does nothing."""

    def __enter__(self):
        import signal
        import threading

        self._previous = None
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, _raise_interrupt)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt
