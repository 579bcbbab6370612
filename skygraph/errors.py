"""User mistakes as exceptions of our own type, recoverable trouble as warnings.

The CLI turns a `SkygraphError` into one line, `skygraph: error: FILE: what is
wrong`, and a non-zero exit; anything else is a bug and keeps its traceback.
An `OSError` that reaches the CLI (a full disk, a read-only folder, an output
path under a file) is one line too, `skygraph: error: PATH: what went wrong`
(`os_error_line`); a command that had already written part of its output when
one struck raises `OutputError(..., partial=True)` instead, and the CLI exits 1
rather than 2, so a script can tell "nothing written" from "some written".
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

    exit_status = 2
    """The CLI's exit status for it."""

    def __init__(self, source: str | Path | None, message: str):
        self.source = None if source is None else str(source)
        self.message = message
        super().__init__(self.one_line())

    def one_line(self) -> str:
        """`SOURCE: message` on one line: runs of whitespace made one space, other
        control characters escaped, and a source holding any quoted as Python's repr."""
        text = printable(" ".join(self.message.split()))
        return f"{quoted(self.source)}: {text}" if self.source else text


def printable(text: str) -> str:
    """`text` with every non-printable character (newline, escape, NUL, ...) escaped as
    Python writes it in a string literal (\\n, \\x1b, \\x00); printable text unchanged."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def quoted(path: str | Path) -> str:
    """A path as an error line names it: as is, or as Python's repr (quoted, escaped)
    when it holds a character that is not printable, so the line stays one line."""
    text = str(path)
    return text if text.isprintable() else repr(text)


class ConfigError(SkygraphError):
    """A configuration file (camera, site, vehicle, detector) is malformed."""


class InputError(SkygraphError):
    """A data file (video, image, log) is missing, unreadable or inconsistent."""


class OutputError(SkygraphError):
    """An output could not be written (an OSError, in words). `partial`: files of the
    run were written before it and are kept; the CLI then exits 1 instead of 2."""

    def __init__(self, source: str | Path | None, message: str, partial: bool = False):
        self.partial = partial
        super().__init__(source, message)

    @property
    def exit_status(self) -> int:
        return 1 if self.partial else 2

    @classmethod
    def from_os_error(cls, exc: OSError, partial: bool = False, path: str | Path | None = None,
                      note: str = "") -> "OutputError":
        """The OSError in words (see os_error_line), naming `path` when the error names
        no file; `note` is added after the words (e.g. what was written before)."""
        source, words = os_error_parts(exc, path)
        return cls(source, f"{words}{'; ' + note if note else ''}", partial)


def os_error_parts(exc: OSError, path: str | Path | None = None) -> tuple[str | None, str]:
    """(the path an OSError is about, what went wrong in words). The path is the file the
    error names (for a rename, the destination, with the source in the words), else
    `path`; the words are the system's message in lower case ("no space left on
    device", "permission denied", "not a directory", "file name too long")."""
    import errno
    import os

    def name(value) -> str | None:
        return os.fsdecode(value) if isinstance(value, (str, bytes, os.PathLike)) else None

    words = exc.strerror or str(exc) or type(exc).__name__
    words = words[:1].lower() + words[1:]
    first, second = name(exc.filename), name(exc.filename2)
    if exc.errno == errno.EEXIST and first is not None and os.path.lexists(first) and not os.path.isdir(first):
        words = "exists and is not a directory"  # what mkdir(exist_ok=True) meets: a file in the way
    if exc.errno == errno.ENOTDIR and first is not None:
        blocker = next((str(p) for p in Path(first).parents if os.path.lexists(p) and not os.path.isdir(p)), None)
        if blocker is not None:
            words = f"{quoted(blocker)} is a file, not a directory"
    if second is not None:
        return second, f"{words} (moving {quoted(first)} there)" if first is not None else words
    source = first if first is not None else (None if path is None else str(path))
    return source, words


def os_error_line(exc: OSError, path: str | Path | None = None) -> str:
    """An OSError as the CLI's one line after `skygraph: error: `: `PATH: words`."""
    source, words = os_error_parts(exc, path)
    return SkygraphError(source, words).one_line()


def interrupted_by_user(exc: BaseException, signalled: bool = False) -> bool:
    """The user stopped the run: a KeyboardInterrupt, or an exception a module's
    initialisation raised because one struck it: pybind11 turns it into ImportError
    ("initialization failed"), numpy into an ImportError of its own, pydantic-core
    into a SchemaError, Python itself (in a class body's __set_name__) into a
    RuntimeError. Such an exception counts when it escaped an import and either
    carries a KeyboardInterrupt in its chain or `signalled` (a SIGINT or SIGTERM came
    meanwhile, see interrupt_signals); any other is a bug and not counted."""
    if isinstance(exc, KeyboardInterrupt):
        return True
    return _escaped_an_import(exc) and (signalled or _caused_by_interrupt(exc))


def _caused_by_interrupt(exc: BaseException) -> bool:
    cause, seen = exc.__cause__ or exc.__context__, 0
    while cause is not None and seen < 16:
        if isinstance(cause, KeyboardInterrupt):
            return True
        cause, seen = cause.__cause__ or cause.__context__, seen + 1
    return False


def _escaped_an_import(exc: BaseException) -> bool:
    """The exception is an ImportError, or came out of a module's body as it was imported
    (its traceback, from where it was caught, passes through a `<module>` frame; the
    import system's own frames are cut from tracebacks)."""
    if isinstance(exc, ImportError):
        return True
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_name == "<module>":
            return True
        tb = tb.tb_next
    return False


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


class interrupt_signals:
    """What the CLI runs every command in. Within it SIGINT and SIGTERM both raise
    KeyboardInterrupt (a signal the parent set to be ignored stays ignored), and each
    one received is remembered (`received`), also where Python cannot raise the
    exception: a KeyboardInterrupt in an import lock's weakref callback or a __del__ is
    swallowed by Python, and here kept off stderr (no "Exception ignored" traceback)
    for the caller to act on. Outside the main thread it does nothing."""

    def __enter__(self):
        import signal
        import threading

        self._start = len(_signals_received)
        self._previous: dict = {}
        self._hook = None
        if threading.current_thread() is threading.main_thread():
            for number in (signal.SIGINT, signal.SIGTERM):
                if signal.getsignal(number) is not signal.SIG_IGN:
                    self._previous[number] = signal.signal(number, _raise_interrupt)
            self._hook = sys.unraisablehook
            sys.unraisablehook = self._unraisable
        return self

    def _unraisable(self, unraisable) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            return  # the signal handler has remembered it
        self._hook(unraisable)

    @property
    def received(self) -> bool:
        """A SIGINT or SIGTERM came since entering."""
        return len(_signals_received) > self._start

    def __exit__(self, *exc) -> None:
        import signal

        for number, previous in self._previous.items():
            signal.signal(number, previous)
        if self._hook is not None:
            sys.unraisablehook = self._hook


#: The signals _raise_interrupt has turned into KeyboardInterrupt, in order.
_signals_received: list[int] = []


def _raise_interrupt(signum, frame):
    _signals_received.append(signum)
    raise KeyboardInterrupt
