"""An output folder as one run writes it: locked, its inputs never touched, its files listed.

`RunFolder(out, command, inputs)` is entered before a run writes anything:

- It refuses (InputError naming DIR) a DIR that is a file, that holds an input of the
  run (a rover log, the video, the flight's site.yaml), or that holds files another
  command's manifest lists (a simulated flight and its truth/ folder, a park run's
  folder for track): a run never writes over what it reads or what another made.
- It takes an exclusive lock, `fcntl.flock` on DIR/.skygraph.lock, held until the run
  ends; the kernel frees it when the process dies, however it dies, so a killed run
  never leaves a stale lock. A second run into DIR is an error naming the holder.
- It removes the files the previous run's manifest lists (and the names this run may
  write), so nothing of an earlier run sits beside this one's.
- It keeps DIR/manifest.json: the command, its state (`running`, then `complete` or
  `partial`), and every file the run has written, each with `partial` when it holds
  only part of what the run would have written. `evaluate` reads only what it lists.

Files are written where the user asked as they are produced; a file rewritten whole
(a CSV at the end of the run) goes to a hidden temporary name and is moved over the
old one, so every file is at any moment either the earlier version or the new one.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import time
from pathlib import Path
from typing import Iterable, Mapping

from skygraph.errors import InputError

MANIFEST = "manifest.json"
LOCK = ".skygraph.lock"
RUNNING_REASON = "the run had not ended when this was written (still running, or killed)"
"""The `reason` of what a run writes while it goes: what a killed run leaves."""
MANIFEST_FORMAT = "skygraph.run-folder/1"
"""`format` of every manifest.json: what tells a skygraph manifest from another file of that name."""

#: What an OS error number means, in the words of the CLI's error lines.
OS_ERROR_WORDS = {
    errno.ENOTDIR: "a parent of it is a file, not a directory",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EROFS: "read-only file system",
    errno.ENAMETOOLONG: "file name too long",
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EISDIR: "is a directory",
    errno.EEXIST: "exists",
    errno.ENOENT: "no such file or directory",
}


def os_error_words(exc: OSError) -> str:
    return OS_ERROR_WORDS.get(exc.errno, (exc.strerror or str(exc)).lower())


def read_manifest(directory: str | Path) -> dict | None:
    """DIR/manifest.json if it is a skygraph manifest, else None (absent, unreadable or another file)."""
    path = Path(directory) / MANIFEST
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT or not isinstance(data.get("files"), dict):
        return None
    return data


def listed_files(directory: str | Path) -> dict[str, dict] | None:
    """name -> entry of every file DIR's manifest lists; None when DIR has no manifest."""
    manifest = read_manifest(directory)
    return None if manifest is None else dict(manifest["files"])


class RunFolder:
    """DIR for one run of `command` (see the module docstring). Use as a context: the
    checks and the lock are taken on entry; `wrote` lists a file; `finish` states how
    the run ended. Leaving without `finish` (an error, Ctrl-C) marks the run partial,
    with the reason, and keeps every file written so far."""

    def __init__(self, out: str | Path, command: str, inputs: Mapping[str, str | Path] | None = None,
                 names: Iterable[str] = ()):
        """`inputs`: role -> path of every file the run reads (checked to lie outside DIR);
        `names`: every file name the run may write (removed on entry when present)."""
        self.out = Path(out)
        self.command = command
        self.inputs = {role: Path(p) for role, p in (inputs or {}).items() if p is not None}
        self.names = tuple(names)
        self._lock = None
        self._files: dict[str, dict] = {}
        self._manifest: dict = {}
        self.finished = False

    # -- entry: the checks, the lock, the previous run's files --------------------------

    def __enter__(self) -> "RunFolder":
        self._refuse_a_file()
        self._refuse_inputs()
        self._refuse_other_commands()
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            self._take_lock()
        except OSError as exc:
            raise InputError(exc.filename or self.out, f"cannot write the output here: {os_error_words(exc)}") from None
        try:
            self._remove_previous()
            self._manifest = {
                "format": MANIFEST_FORMAT, "command": self.command, "state": "running", "reason": "",
                "pid": os.getpid(), "host": socket.gethostname(), "started_utc": _utc_now(), "finished_utc": None,
                "inputs": {role: str(p) for role, p in self.inputs.items()}, "files": {},
            }
            self._write_manifest()
        except BaseException:
            self._release()
            raise
        return self

    def _refuse_a_file(self) -> None:
        if self.out.exists() and not self.out.is_dir():
            raise InputError(self.out, "exists and is not a directory")
        for parent in self.out.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise InputError(self.out, f"{parent} is a file, not a directory")
                break

    def _refuse_inputs(self) -> None:
        out = self.out.resolve()
        for role, path in self.inputs.items():
            where = path.resolve()
            if where == out or out in where.parents:
                raise InputError(self.out, f"holds the {role} {path} that this run reads: write the outputs "
                                           "elsewhere (--out), so the inputs are never overwritten")

    def _refuse_other_commands(self) -> None:
        out = self.out.resolve()
        for folder in (out, *out.parents):
            manifest = read_manifest(folder)
            if manifest is None or manifest.get("command") == self.command:
                continue
            inside = [name for name in manifest["files"] if out == folder or out in (folder / name).parents]
            if inside:
                made = "" if folder == out else f" ({folder / MANIFEST})"
                raise InputError(self.out, f"holds files written by skygraph {manifest.get('command')}{made}, e.g. "
                                           f"{inside[0]}: write the outputs elsewhere (--out)")

    def _take_lock(self) -> None:
        import fcntl

        handle = open(self.out / LOCK, "a+", encoding="utf-8")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                handle.close()
                raise
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise InputError(self.out, f"another skygraph run is writing here ({holder}): wait for it to end, "
                                       "or write elsewhere (--out)") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} on {socket.gethostname()}, skygraph {self.command}, since {_utc_now()}\n")
        handle.flush()
        self._lock = handle

    def _remove_previous(self) -> None:
        previous = listed_files(self.out) or {}
        for name in {*previous, *self.names}:
            path = self.out / name
            if path.is_file() and self._within(path):
                path.unlink()
        for leftover in self.out.glob(".*.tmp*"):
            if leftover.is_file():
                leftover.unlink(missing_ok=True)  # a killed run's half-written replacement

    def _within(self, path: Path) -> bool:
        return self.out.resolve() in path.resolve().parents

    # -- while the run writes ------------------------------------------------------

    def path(self, name: str) -> Path:
        return self.out / name

    def wrote(self, name: str, partial: bool = False, note: str = "") -> Path:
        """List DIR/name as this run's (partial: it holds only part of what the run would
        write, e.g. the frames read so far), and rewrite the manifest. A partial CSV or TUM
        file gets `# partial: <note>` as its first line if it has none."""
        if partial and note and name.endswith((".csv", ".tum")):
            from skygraph.outputs import mark_partial

            mark_partial(self.out / name, note)
        self._files[name] = {"partial": bool(partial)}
        self._write_manifest()
        return self.out / name

    def forget(self, name: str) -> None:
        """DIR/name is no longer this run's (removed, or never finished)."""
        if self._files.pop(name, None) is not None:
            self._write_manifest()

    def wrote_present(self, names: Iterable[str], partial: bool = False, note: str = "") -> list[Path]:
        """`wrote` for each of `names` that is in DIR (a writer that writes a file only
        when it has something to say)."""
        return [self.wrote(name, partial, note) for name in names if (self.out / name).is_file()]

    @property
    def files(self) -> dict[str, dict]:
        return dict(self._files)

    def finish(self, partial: bool = False, reason: str = "") -> None:
        """The run ended: `complete`, or `partial` with why. The lock is released."""
        if self.finished:
            return
        self.finished = True
        self._manifest.update(state="partial" if partial else "complete", reason=reason, finished_utc=_utc_now())
        try:
            self._write_manifest()
        finally:
            self._release()

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.finished:
            return
        if exc_type is None:
            self.finish()
        elif issubclass(exc_type, KeyboardInterrupt):
            self.finish(partial=True, reason="interrupted")
        else:
            self.finish(partial=True, reason=f"stopped by an error: {' '.join(str(exc).split())}"[:500])

    # -- the manifest and the lock ---------------------------------------------------

    def _write_manifest(self) -> None:
        from skygraph.outputs import write_json

        self._manifest["files"] = {name: self._files[name] for name in sorted(self._files)}
        write_json(self.out / MANIFEST, self._manifest)

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.close()  # closing the file releases the flock
            self._lock = None


class held_interrupts:
    """Within it, SIGINT and SIGTERM wait: a Ctrl-C that comes meanwhile is raised as
    KeyboardInterrupt when it ends, so a short write (a set of CSVs, the manifest) is
    never cut in the middle. Only the main thread can hold them; elsewhere it does nothing.
    The handlers, not the signal mask: another thread (a decoder's) may take a
    process-directed signal, and Python runs its handler in the main thread anyway."""

    def __enter__(self) -> "held_interrupts":
        import signal
        import threading

        self.caught: list[int] = []
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, lambda number, frame: self.caught.append(number))
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        import signal

        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        if self.caught and exc_type is None:
            raise KeyboardInterrupt  # the signal that came meanwhile, now that the write is whole


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
