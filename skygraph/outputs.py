"""The CSV, TUM and JSON files of the contract: one writer and one reader each.

Estimates (`track`) and ground truth (`simulate`) share these, so the two can
never disagree on a column. Every file is written to a temporary name and moved
into place, so an interrupted run never leaves half a file under the real name;
`GrowingCsv` is the exception, a file appended row by row while a run goes.

A CSV or TUM file that holds only part of a run starts with comment lines,
`# partial: <why>` (`PARTIAL_PREFIX`); `read_csv` skips lines starting with `#`,
as pandas (`comment="#"`) and evo's TUM reader do.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from skygraph.errors import InputError

CAMERA_COLUMNS = ("t", "frame", "x", "y", "z", "qx", "qy", "qz", "qw")
TARGET_COLUMNS = ("t", "frame", "x", "y", "z", "std_x", "std_y", "std_z")
TRUTH_TARGET_COLUMNS = ("t", "frame", "x", "y", "z")
PARTIAL_PREFIX = "# partial: "
"""The first line of a CSV or TUM file that holds only part of a run."""


def temporary_name(path: str | Path) -> Path:
    """The hidden name a file is written under before it is moved over `path`."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def atomic_write_text(path: str | Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)  # a full disk leaves no half-written file behind
        # The error names the file the user asked for, not the hidden name it was written under.
        raise type(exc)(exc.errno, exc.strerror, str(path)) from None
    except BaseException:
        tmp.unlink(missing_ok=True)  # nor does a Ctrl-C
        raise


def partial_lines(note: str) -> str:
    """`# partial: <note>` lines (one per line of the note)."""
    return "".join(f"{PARTIAL_PREFIX}{line}\n" for line in note.splitlines() or [""])


def mark_partial(path: str | Path, note: str) -> None:
    """Put `# partial: <note>` in front of a CSV or TUM file (once: a file marked already is
    left as it is)."""
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    if not text.startswith(PARTIAL_PREFIX):
        atomic_write_text(path, partial_lines(note) + text)


def write_json(path: str | Path, data: dict) -> None:
    """JSON as the standard has it: NaN and infinities (a rate of no frames) become null."""
    text = json.dumps(_finite(data), indent=2, sort_keys=False, default=_json_default, allow_nan=False)
    atomic_write_text(path, text + "\n")


def _finite(value):
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, np.ndarray):
        return _finite(value.tolist())
    if isinstance(value, (float, np.floating)) and not np.isfinite(value):
        return None
    return value


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


#: Columns of our CSVs that hold text, not numbers: `read_csv` leaves them out.
TEXT_COLUMNS = ("utc",)


def utc_text(utc_ns: int) -> str:
    """ISO 8601 in UTC to the microsecond, e.g. 2024-06-12T09:30:00.387000Z (RFC 3339)."""
    seconds, ns = divmod(int(utc_ns), 1_000_000_000)
    moment = dt.datetime.fromtimestamp(seconds, tz=dt.timezone.utc).replace(microsecond=ns // 1000)
    return moment.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def _with_utc(columns: Sequence[str], rows: Iterable[Sequence], t_s, video_start_utc_ns: int | None):
    """The columns and rows with a trailing `utc` (each row's t after the video's UTC
    start) when that start is known; as they are otherwise."""
    if video_start_utc_ns is None:
        return columns, rows
    stamps = [video_start_utc_ns + round(float(t) * 1e9) for t in t_s]
    return (*columns, "utc"), ((*row, utc_text(ns)) for row, ns in zip(rows, stamps))


def write_csv(path: str | Path, columns: Sequence[str], rows: Iterable[Sequence]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(_format(v) for v in row)
    atomic_write_text(path, buffer.getvalue())


def _format(value) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return ""
    return f"{float(value):.6f}" if abs(float(value)) < 1e5 else repr(float(value))


@dataclass(frozen=True)
class Table:
    """A CSV file read back: column name -> float array (empty cells are NaN)."""

    path: Path
    columns: dict[str, np.ndarray]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0


def read_csv(path: str | Path, required: Sequence[str]) -> Table:
    """A CSV of numbers with a header naming at least `required`; TEXT_COLUMNS (utc) are
    read past. InputError `FILE: what is wrong` for a missing file, column or number."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    with path.open(newline="", encoding="utf-8") as handle:
        reader = csv.reader(line for line in handle if not line.startswith("#"))
        header = next(reader, None)
        if header is None:
            raise InputError(path, f"empty file (expected a header {','.join(required)})")
        header = [h.strip() for h in header]
        missing = [c for c in required if c not in header]
        if missing:
            raise InputError(path, f"missing column(s) {', '.join(missing)} (header is {','.join(header)})")
        numeric = [i for i, name in enumerate(header) if name not in TEXT_COLUMNS]
        values: list[list[float]] = []
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise InputError(path, f"line {line_no}: expected {len(header)} values, got {len(row)}")
            try:
                values.append([float(row[i]) if row[i].strip() else np.nan for i in numeric])
            except ValueError:
                raise InputError(path, f"line {line_no}: expected numbers, got {','.join(row)}") from None
    array = np.array(values, dtype=float).reshape(-1, len(numeric))
    return Table(path, {header[i]: array[:, k] for k, i in enumerate(numeric)})


# --- poses -----------------------------------------------------------------


def quaternion_xyzw(site_R_cam: np.ndarray) -> np.ndarray:
    """Hamilton quaternion, scalar last, of a rotation matrix (or a stack of them)."""
    return Rotation.from_matrix(site_R_cam).as_quat()


def rotation_from_xyzw(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q).as_matrix()


def write_camera_csv(path: str | Path, t_s: np.ndarray, frames: np.ndarray, site_T_cam: np.ndarray,
                     video_start_utc_ns: int | None = None) -> None:
    """camera.csv: the camera centre in the site frame and the rotation taking
    OpenCV camera axes (x right, y down, z forward) to site axes; a `utc` column
    when the video's UTC start is known."""
    site_T_cam = np.asarray(site_T_cam).reshape(-1, 4, 4)
    quats = quaternion_xyzw(site_T_cam[:, :3, :3]) if len(site_T_cam) else np.zeros((0, 4))
    rows = (
        (float(t), int(f), *site_T_cam[i, :3, 3], *quats[i])
        for i, (t, f) in enumerate(zip(t_s, frames))
    )
    write_csv(path, *_with_utc(CAMERA_COLUMNS, rows, t_s, video_start_utc_ns))


def read_camera_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s, frames, site_T_cam Nx4x4) from camera.csv."""
    table = read_csv(path, CAMERA_COLUMNS)
    n = len(table)
    site_T_cam = np.tile(np.eye(4), (n, 1, 1))
    if n:
        site_T_cam[:, :3, :3] = rotation_from_xyzw(np.column_stack([table[c] for c in ("qx", "qy", "qz", "qw")]))
        site_T_cam[:, :3, 3] = np.column_stack([table[c] for c in ("x", "y", "z")])
    return table["t"], table["frame"].astype(int), site_T_cam


def write_target_csv(path: str | Path, t_s, frames, site_t_target, std_m=None,
                     video_start_utc_ns: int | None = None) -> None:
    """<name>.csv: the target marker centre in the site frame, with 1-sigma per axis
    (empty when unknown), and a `utc` column when the video's UTC start is known.
    Truth files leave out the std columns."""
    site_t_target = np.asarray(site_t_target, dtype=float).reshape(-1, 3)
    if std_m is None:
        write_csv(path, TRUTH_TARGET_COLUMNS, ((float(t), int(f), *p) for t, f, p in zip(t_s, frames, site_t_target)))
        return
    std_m = np.asarray(std_m, dtype=float).reshape(-1, 3)
    rows = ((float(t), int(f), *p, *s) for t, f, p, s in zip(t_s, frames, site_t_target, std_m))
    write_csv(path, *_with_utc(TARGET_COLUMNS, rows, t_s, video_start_utc_ns))


def read_target_csv(path: str | Path) -> Table:
    return read_csv(path, TRUTH_TARGET_COLUMNS)


def write_tum(path: str | Path, t_s, site_t_target, site_q_xyzw=None) -> None:
    """TUM trajectory format (evo): `timestamp tx ty tz qx qy qz qw`, space separated.
    A marker centre without orientation gets the identity quaternion."""
    site_t_target = np.asarray(site_t_target, dtype=float).reshape(-1, 3)
    if site_q_xyzw is None:
        site_q_xyzw = np.tile([0.0, 0.0, 0.0, 1.0], (len(site_t_target), 1))
    lines = [tum_line(t, p, q) for t, p, q in zip(t_s, site_t_target, site_q_xyzw)]
    atomic_write_text(path, "".join(line + "\n" for line in lines))


def tum_line(t_s: float, site_t_target, site_q_xyzw=(0.0, 0.0, 0.0, 1.0)) -> str:
    """One line of a TUM file: the time to the nanosecond, the rest to the micrometre."""
    return " ".join(f"{v:.9f}" if i == 0 else f"{v:.6f}" for i, v in enumerate((float(t_s), *site_t_target,
                                                                                  *site_q_xyzw)))


FEATURE_COLUMNS = ("marker_id", "x", "y", "z", "yaw", "std_x", "std_y", "std_z", "survey_x", "survey_y", "survey_z",
                   "frames_seen")


def write_features_csv(path: str | Path, features) -> None:
    """features.csv: each feature marker as the smoother estimates it from the whole
    flight (centre in the site frame, yaw in radians from east, 1-sigma per axis,
    empty when unknown) beside the surveyed centre it was given; `features` are
    skygraph.estimation.types.FeatureState."""
    rows = []
    for f in features:
        std = np.full(3, np.nan) if f.cov_site_t_marker is None else np.sqrt(np.diag(f.cov_site_t_marker))
        rows.append((int(f.marker_id), *f.site_t_marker, float(f.yaw_rad), *std, *f.survey_site_t_marker,
                     int(f.frames_seen)))
    write_csv(path, FEATURE_COLUMNS, rows)


def read_features_csv(path: str | Path) -> Table:
    return read_csv(path, FEATURE_COLUMNS)


# --- a CSV written while the run goes ---------------------------------------------


class GrowingCsv:
    """A CSV appended a row at a time and flushed to the OS every `flush_rows` rows, so a
    run killed at any moment leaves the rows written until shortly before. It starts
    with `# partial: <note>`: a finished run replaces it with the whole file."""

    def __init__(self, path: str | Path, columns: Sequence[str], note: str, flush_rows: int = 250,
                 separator: str = ","):
        self.path = Path(path)
        self._handle = self.path.open("w", encoding="utf-8", newline="")
        self._separator = separator
        self._flush_rows = flush_rows
        self._pending = 0
        self._handle.write(partial_lines(note))
        if columns:
            self._handle.write(separator.join(columns) + "\n")
        self._handle.flush()

    def row(self, values: Sequence) -> None:
        self._handle.write(self._separator.join(_format(v) for v in values) + "\n")
        self._pending += 1
        if self._pending >= self._flush_rows:
            self.flush()

    def line(self, text: str) -> None:
        self._handle.write(text + "\n")
        self._pending += 1
        if self._pending >= self._flush_rows:
            self.flush()

    def flush(self) -> None:
        self._handle.flush()
        self._pending = 0

    def close(self) -> None:
        if not self._handle.closed:
            self._handle.close()
