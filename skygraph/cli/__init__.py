"""The `skygraph` command: one console script, one module per subcommand.

Each `skygraph/cli/<name>.py` has `HELP`, `add_arguments(parser)` and
`run(args) -> int`. Modules are imported only for the command being run, so
`skygraph --help` stays fast and heavy imports (open3d, gtsam) stay lazy.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from skygraph import __version__

#: name -> one-line help; the module is skygraph.cli.<name>.
COMMANDS: dict[str, str] = {
    "calibrate": "calibrate a camera from chessboard or ChArUco images or video",
    "detect": "detect fiducial markers in images or a video",
    "simulate": "render a simulated flight with exact ground truth",
    "track": "estimate camera poses and target trajectories from a flight",
    "batch": "track many flights on a local process pool or a Dask cluster",
    "park": "map parking spots and measure car-to-spot distances",
    "merge": "merge the spot maps of several park runs over the same lot",
    "evaluate": "compare estimates with ground truth",
    "replay": "print an MCAP log's topics and export its CSVs",
    "demo": "simulate, track, evaluate and report on a built-in flight",
    "report": "write the HTML report of track output directories",
}


class _Parser(argparse.ArgumentParser):
    """argparse with the contract's error line: usage, then `skygraph: error: ...` last."""

    def error(self, message: str):
        self.print_usage(sys.stderr)
        where = self.prog.removeprefix("skygraph").strip()
        self.exit(2, f"skygraph: error: {where + ': ' if where else ''}{message}\n")


def build_parser(load: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(
        prog="skygraph",
        description="Centimetre-accurate ground truth from drone video of fiducial markers.",
    )
    parser.add_argument("--version", action="version", version=f"skygraph {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)
    for name, help_text in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        # Only the command being run is imported; the others get a placeholder parser.
        if load in (name, "*"):
            importlib.import_module(f"skygraph.cli.{name}").add_arguments(p)
        else:
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def _known_errors() -> tuple[type[BaseException], ...]:
    from skygraph.datasets.errors import DataFileError
    from skygraph.errors import SkygraphError

    return (SkygraphError, DataFileError)


def _error(line: str, status: int) -> int:
    """`skygraph: error: <line>` as the last line on stderr; returns `status`."""
    print(f"skygraph: error: {line}", file=sys.stderr)
    return status


def _interrupted() -> int:
    """The interrupt's line and exit status 130, whatever the interpreter remembers.

    CPython flags a KeyboardInterrupt that ends code run through PyRun_String (as
    pybind11 runs an extension's initialisation, gtsam's) and at exit kills the
    process with SIGINT even though it was handled here; an empty string run the
    same way clears the flag, so the exit status is 130 every time."""
    import ctypes

    try:
        ctypes.pythonapi.PyRun_SimpleString(b"")
    except (AttributeError, OSError):  # not CPython: nothing remembered to clear
        pass
    return _error("interrupted", 130)


def _output_path(args: argparse.Namespace | None):
    """What the command writes (--out, replay's --export), to name when an OSError names no file."""
    return None if args is None else getattr(args, "out", None) or getattr(args, "export", None)


def main(argv: list[str] | None = None) -> int:
    """Run one command; its exit status. Every way a command can fail on the user's side
    ends in one last stderr line, `skygraph: error: ...`:

    - SkygraphError (and DataFileError): its one line, exit 2 (an OutputError about
      output already partly written: exit 1);
    - OSError (a full disk, a read-only or immutable folder, --out under a file, a
      file name too long): `PATH: what went wrong`, exit 2;
    - Ctrl-C or SIGTERM at any moment from here on, while the command's modules
      import too (also when a module's initialisation turns it into another
      exception, an ImportError or pydantic's SchemaError, or Python swallows it in
      an import's callback): `interrupted`, exit 130.

    Any other exception is a bug and keeps its traceback. Run as the program (`argv`
    None), a Ctrl-C or SIGTERM after the command, while Python shuts down (joining a
    process pool's threads), ends the process at once with the command's status."""
    try:
        status = _main(argv)
    except KeyboardInterrupt:  # also one that strikes before skygraph.errors is imported
        status = _interrupted()
    if argv is None:
        _exit_on_signal(status)
    return status


def _exit_on_signal(status: int) -> None:
    """From now on SIGINT and SIGTERM end the process with `status`: the command is done
    and has said so; a traceback from the interpreter's shutdown would only confuse."""
    import os
    import signal
    import threading

    for stream in (sys.stdout, sys.stderr):  # what the command printed is out before any early exit
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda number, frame: os._exit(status))


def _main(argv: list[str] | None) -> int:
    from skygraph.errors import (
        SkygraphError, interrupt_signals, interrupted_by_user, os_error_line, show_warnings,
    )

    args = None
    signals = interrupt_signals()
    try:
        # A `kill` (or a scheduler's stop) ends every command as Ctrl-C does: with what it has written.
        with signals:
            argv = list(sys.argv[1:] if argv is None else argv)
            command = next((a for a in argv if not a.startswith("-")), None)
            parser = build_parser(command if command in COMMANDS else None)
            args = parser.parse_args(argv)
            module = importlib.import_module(f"skygraph.cli.{args.command}")
            if signals.received:  # a Ctrl-C Python swallowed while the modules imported
                raise KeyboardInterrupt
            show_warnings()  # `skygraph: warning: ...` lines on stderr, as the contract has them
            status = int(module.run(args) or 0)
            if signals.received:  # swallowed where the command imported more: still a stop, never exit 0
                raise KeyboardInterrupt
            return status
    except KeyboardInterrupt:
        return _interrupted()
    except SkygraphError as exc:
        return _error(exc.one_line(), exc.exit_status)
    except _known_errors() as exc:  # DataFileError: the same line as a SkygraphError's
        return _error(SkygraphError(exc.source, exc.message).one_line(), 2)
    except BrokenPipeError:
        return 0
    except OSError as exc:
        return _error(os_error_line(exc, _output_path(args)), 2)
    except Exception as exc:
        if interrupted_by_user(exc, signals.received):  # a module's initialisation cut by the interrupt
            return _interrupted()
        raise


if __name__ == "__main__":
    sys.exit(main())
