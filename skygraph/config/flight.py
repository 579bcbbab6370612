"""flight.yaml: one flight directory of `skygraph batch`, its name, files and track options.

```yaml
name: north-lane                 # its output directory under --out (default: the directory's name)
video: DJI_0001.MP4              # file names relative to the flight directory
camera: ../shared/camera.yaml
site: site.yaml
track:                           # skygraph track options by long name, - or _ alike
  method: smoother
  telemetry: DJI_0001.SRT        # paths relative to the flight directory
  gps: {roller1: gps/roller1.csv}   # or [roller1=gps/roller1.csv]
  video_start: 2024-06-12T09:30:00.387Z
  no-report: false               # a flag: true or false
  max-frames: null               # null: track's default, whatever the batch's command line says
```

Every key is optional, the file too. A value is read as `skygraph track` reads
the option's text (an int, a float, one of the choices); a mistake is a
ConfigError naming flight.yaml and the option.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from skygraph.config import load_yaml_mapping
from skygraph.config.files import quoted_key
from skygraph.errors import ConfigError
from skygraph.paving.request import CHOICES, LAYOUT_FIELDS, OPTIONS

FLIGHT_FILE = "flight.yaml"
FLIGHT_KEYS = ("name", "video", "camera", "site", "track")

#: flight.yaml's track keys (track's long options without the dashes) -> the TrackRequest field.
TRACK_KEYS: dict[str, str] = {option[2:]: name for name, (option, _) in OPTIONS.items() if name not in LAYOUT_FIELDS}


@dataclass(frozen=True)
class FlightSpec:
    """What a flight's flight.yaml says; None (or an empty `track`) where it says nothing."""

    path: Path
    """The flight.yaml (which need not exist)."""
    name: str | None = None
    """The flight's name: its output directory under the batch's --out."""
    video: Path | None = None
    camera: Path | None = None
    site: Path | None = None
    """Files, the flight directory joined to the names given."""
    track: Mapping[str, Any] = field(default_factory=dict)
    """TrackRequest field -> value, in the file's order; None: track's default."""


def load_flight_spec(flight_dir: Path) -> FlightSpec:
    """FLIGHT_DIR/flight.yaml, read and checked (an empty spec when there is none)."""
    path = flight_dir / FLIGHT_FILE
    if not path.is_file():
        return FlightSpec(path)
    spec = load_yaml_mapping(path)
    unknown = sorted(set(spec) - set(FLIGHT_KEYS))
    if unknown:
        raise ConfigError(path, f"unknown key {quoted_key(unknown[0], quotes=True)}; expected {', '.join(FLIGHT_KEYS)}")
    name = spec.get("name")
    if name is not None and (not isinstance(name, str) or not name.strip() or "/" in name or name in (".", "..")):
        raise ConfigError(path, f"name: expected a directory name (no '/'), got {name!r}")
    files = {}
    for key in ("video", "camera", "site"):
        given = spec.get(key)
        if given is not None and (not isinstance(given, str) or not given):
            raise ConfigError(path, f"{key}: expected a file name, got {given!r}")
        files[key] = None if given is None else flight_dir / given
    return FlightSpec(path, name, track=_track_fields(spec.get("track"), path, flight_dir), **files)


def _track_fields(track, path: Path, flight_dir: Path) -> dict[str, Any]:
    if track is None:
        return {}
    if not isinstance(track, dict):
        raise ConfigError(path, f"track: expected a mapping of skygraph track options, got {type(track).__name__}")
    fields: dict[str, Any] = {}
    for key, value in track.items():
        name = TRACK_KEYS.get(str(key).replace("_", "-"))
        if name is None:
            raise ConfigError(path, f"track: unknown option {quoted_key(key, quotes=True)}; expected one of {', '.join(TRACK_KEYS)}")
        fields[name] = None if value is None else _track_value(name, value, path, flight_dir)
    return fields


def _track_value(name: str, value, path: Path, flight_dir: Path):
    """The field value of one track option's YAML value."""
    option, kind = OPTIONS[name]
    if kind in ("flag", "no-flag"):
        if not isinstance(value, bool):
            raise ConfigError(path, f"track: {option[2:]}: expected true or false, got {value!r}")
        return value if kind == "flag" else not value
    if kind == "gps":
        # TARGET: FILE pairs (or TARGET=FILE strings), the files relative to the flight.
        pairs = value.items() if isinstance(value, dict) else [str(v).partition("=")[::2] for v in
                                                               (value if isinstance(value, list) else [value])]
        return tuple((str(target), flight_dir / str(file)) for target, file in pairs)
    if isinstance(value, (list, dict)):
        raise ConfigError(path, f"track: {option[2:]}: expected one value, got {value!r}")
    # YAML reads an unquoted ISO time as a datetime; the rest is read as track reads its text.
    text = value.isoformat() if isinstance(value, (datetime.date, datetime.datetime)) else str(value)
    if kind == "path":
        return flight_dir / text
    if kind == "choice":
        if text not in CHOICES[name]:
            raise _parse_error(path, option, f"invalid choice: {text!r} (choose from "
                                             f"{', '.join(map(repr, CHOICES[name]))})")
        return text
    if kind in ("int", "float"):
        try:
            return int(text) if kind == "int" else float(text)
        except ValueError:
            raise _parse_error(path, option, f"invalid {kind} value: {text!r}") from None
    if kind == "utc":
        from skygraph.paving.aids import parse_video_start

        return parse_video_start(text)
    from skygraph.logs.base import parse_start_time_ns

    return parse_start_time_ns(text)


def _parse_error(path: Path, option: str, problem: str) -> ConfigError:
    """A value track's parser would refuse, in its words."""
    return ConfigError(path, f"track options: argument {option}: {problem}")
