"""Reading a run.mcap back: what it holds per topic, its messages decoded, and the
contract's CSV files written again from the log alone.

A finished log is read through its summary (statistics, chunk and message
indexes: nothing is decompressed to list it). A log without a summary, e.g.
from a run that was killed, is scanned from the start up to where it breaks,
with a warning saying how much could be read.

Damage (bits changed after the file was written) is found by the CRCs the file
carries (the summary's, each chunk's) and by records that do not decode; a
damaged finished log is an InputError naming the file (`damaged MCAP: ...`),
and `export_csvs` then writes nothing: every message is read before the first
file is written.
"""

from __future__ import annotations

import io
import json
import math
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Iterator, Optional

import numpy as np
import zstandard
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Message, MessageIndex, Metadata, Schema
from google.protobuf.message import DecodeError
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from skygraph.errors import InputError, OutputError, warn
from skygraph.logs.track import (
    RUN_METADATA,
    TOPIC_CAMERA_POSE,
    TOPIC_DIAGNOSTICS,
    TOPIC_MAP,
    equipment_pose_topic,
)
from skygraph.logs.base import END_METADATA
from skygraph.outputs import (
    CAMERA_COLUMNS, FEATURE_COLUMNS, PARTIAL_PREFIX, mark_partial, write_csv, write_target_csv, write_tum,
)
from skygraph.parking.park import DISTANCE_COLUMNS, SPOT_COLUMNS, VEHICLE_COLUMNS
from skygraph.logs.park import RUN_METADATA as PARK_METADATA
from skygraph.logs.park import TOPIC_SPOTS

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
# What a record cut off by the end of the file raises inside the mcap library.
_TRUNCATION_ERRORS = (McapError, EOFError, struct.error, ValueError, IndexError, zstandard.ZstdError)
# What damaged bytes raise while records are read and decoded: the above (a CRC mismatch
# is a ValueError), protobuf's on a damaged message, and from a damaged schema the
# TypeError of protobuf's descriptor pool or a KeyError of a missing id.
_DAMAGE_ERRORS = (*_TRUNCATION_ERRORS, DecodeError, TypeError, KeyError)
FOOTER_BYTES = 1 + 8 + 8 + 8 + 4
"""The footer record: opcode, length, summary_start, summary_offset_start, summary_crc."""


@dataclass(frozen=True)
class TopicStats:
    topic: str
    schema: str
    """Schema name ("" for a channel without one)."""
    message_count: int
    start_ns: int | None
    """Log time of the first message, ns (None when the topic has none)."""
    end_ns: int | None


@dataclass(frozen=True)
class LogInfo:
    """What `skygraph replay` prints about one MCAP file."""

    path: Path
    topics: tuple[TopicStats, ...]
    """Sorted by topic name."""
    indexed: bool
    """True when read from the summary section; False when the file had to be scanned."""
    truncated: bool
    """True when the file ends before its footer (everything up to there was read)."""
    attachments: tuple[str, ...] = ()
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def message_count(self) -> int:
        return sum(t.message_count for t in self.topics)

    @property
    def time_range_ns(self) -> tuple[int, int] | None:
        starts = [t.start_ns for t in self.topics if t.start_ns is not None]
        ends = [t.end_ns for t in self.topics if t.end_ns is not None]
        return (min(starts), max(ends)) if starts else None


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes JSON channels (the diagnostics) to Python objects."""

    def decoder_for(self, message_encoding: str, schema: Optional[Schema]) -> Optional[Callable[[bytes], Any]]:
        if message_encoding != MessageEncoding.JSON:
            return None
        return lambda data: json.loads(data)


def decoder_factories() -> list[McapDecoderFactory]:
    return [ProtobufDecoderFactory(), JsonDecoderFactory()]


# ---------------------------------------------------------------------------
# opening


def _open(path: Path) -> IO[bytes]:
    if not path.exists():
        raise InputError(path, "no such file")
    if not path.is_file():
        raise InputError(path, "not a file")
    stream = path.open("rb")
    head = stream.read(len(MAGIC))
    if head != MAGIC:
        stream.close()
        raise InputError(path, "not an MCAP file (it does not start with the MCAP magic bytes)")
    return stream


def _finished(stream: IO[bytes]) -> bool:
    """The file ends with the closing magic (a footer was written)."""
    size = stream.seek(0, io.SEEK_END)
    if size < 2 * len(MAGIC) + 1:
        return False
    stream.seek(-len(MAGIC), io.SEEK_END)
    return stream.read(len(MAGIC)) == MAGIC


def _check_summary_crc(path: Path, stream: IO[bytes]) -> None:
    """InputError when the footer's summary CRC (when the writer computed one) does not
    match the summary's bytes: the indexes a reader would follow are damaged."""
    size = stream.seek(0, io.SEEK_END)
    footer_at = size - len(MAGIC) - FOOTER_BYTES
    if footer_at < len(MAGIC):
        return
    stream.seek(footer_at)
    footer = stream.read(FOOTER_BYTES)
    if footer[0] != 0x02:
        raise InputError(path, f"damaged MCAP: no footer record before the closing magic (opcode {footer[0]:#04x})")
    summary_start, _offsets, crc = struct.unpack("<QQI", footer[9:])
    if summary_start == 0 or crc == 0:
        return
    if not len(MAGIC) <= summary_start <= footer_at:
        raise InputError(path, f"damaged MCAP: the footer places the summary at byte {summary_start} of {size}")
    stream.seek(summary_start)
    if zlib.crc32(stream.read(size - len(MAGIC) - 4 - summary_start)) != crc:
        raise InputError(path, "damaged MCAP: the summary's CRC does not match its bytes (changed after it was "
                               "written)")


def _indexed_reader(path: Path, stream: IO[bytes]) -> SeekingReader | None:
    """A reader over the summary (checking its CRC and each chunk's), or None when there
    is none to use."""
    if not _finished(stream):
        return None
    _check_summary_crc(path, stream)
    stream.seek(0)
    reader = SeekingReader(stream, validate_crcs=True, decoder_factories=decoder_factories())
    try:
        summary = reader.get_summary()
    except _TRUNCATION_ERRORS as exc:
        raise InputError(path, f"corrupt MCAP summary ({exc})") from None
    if summary is None or summary.statistics is None or not summary.chunk_indexes:
        return None
    return reader


# ---------------------------------------------------------------------------
# scanning a file without (usable) summary


@dataclass
class _Scan:
    """Records read from the start of a file, up to where it breaks."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[str] = field(default_factory=list)
    attachment_data: dict[str, bytes] = field(default_factory=dict)
    truncated: bool = False
    bytes_read: int = 0


def _scan(stream: IO[bytes], scan: _Scan) -> Iterator[tuple[Channel, Message]]:
    """Messages in file order; fills `scan` as it goes and stops quietly where the file breaks."""
    stream.seek(0)
    # A chunk whose CRC does not match ends the scan as a cut does: nothing damaged is decoded.
    records = StreamReader(stream, skip_magic=False, validate_crcs=True).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except _TRUNCATION_ERRORS:
            scan.truncated = True
            return
        scan.bytes_read = stream.tell()
        if isinstance(record, Schema):
            scan.schemas[record.id] = record
        elif isinstance(record, Channel):
            scan.channels[record.id] = record
        elif isinstance(record, Metadata):
            scan.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            scan.attachments.append(record.name)
            scan.attachment_data[record.name] = bytes(record.data)
        elif isinstance(record, Message) and record.channel_id in scan.channels:
            yield scan.channels[record.channel_id], record


def _warn_truncated(path: Path, scan: _Scan, messages: int) -> None:
    size = path.stat().st_size
    warn(f"{path}: truncated MCAP (no footer, the run did not finish writing it): read {messages} messages "
         f"from the first {scan.bytes_read} of {size} bytes; the rest is lost")


# ---------------------------------------------------------------------------
# reading


def read_info(path: str | Path) -> LogInfo:
    """Per-topic message counts, schemas and log-time ranges, from the summary when the file has one."""
    path = Path(path)
    with _open(path) as stream:
        reader = _indexed_reader(path, stream)
        if reader is not None:
            try:
                return _info_from_summary(path, stream, reader)
            except _DAMAGE_ERRORS as exc:
                raise InputError(path, f"damaged MCAP ({_reason(exc)})") from None
        return _info_from_scan(path, stream)


def _reason(exc: BaseException) -> str:
    """A reader's exception in at most a line: its type and the start of its message."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200]}" if text else type(exc).__name__


def _info_from_summary(path: Path, stream: IO[bytes], reader: SeekingReader) -> LogInfo:
    summary = reader.get_summary()
    times = _times_from_message_indexes(stream, summary)
    if times is None:  # chunks without message indexes: the times need a scan
        return _info_from_scan(path, stream)
    counts = summary.statistics.channel_message_counts
    topics = []
    for channel_id, channel in summary.channels.items():
        schema = summary.schemas.get(channel.schema_id)
        start, end = times.get(channel_id, (None, None))
        count = int(counts.get(channel_id, 0))
        topics.append(TopicStats(channel.topic, schema.name if schema else "", count, start, end))
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    attachments = tuple(a.name for a in summary.attachment_indexes)
    return LogInfo(path, tuple(sorted(topics, key=lambda t: t.topic)), True, False, attachments, metadata)


def _times_from_message_indexes(stream: IO[bytes], summary) -> dict[int, tuple[int, int]] | None:
    """channel id -> (first, last) log time, from the message index records after each chunk."""
    times: dict[int, tuple[int, int]] = {}
    for chunk in summary.chunk_indexes:
        if not chunk.message_index_offsets:
            return None
        for channel_id, offset in chunk.message_index_offsets.items():
            stream.seek(offset)
            index = next(StreamReader(stream, skip_magic=True).records)
            if not isinstance(index, MessageIndex):
                return None
            if not index.records:
                continue
            stamps = [t for t, _ in index.records]
            lo, hi = min(stamps), max(stamps)
            if channel_id in times:
                lo, hi = min(lo, times[channel_id][0]), max(hi, times[channel_id][1])
            times[channel_id] = (lo, hi)
    return times


def _info_from_scan(path: Path, stream: IO[bytes]) -> LogInfo:
    scan = _Scan()
    counts: dict[int, list[int]] = {}
    for channel, message in _scan(stream, scan):
        entry = counts.setdefault(channel.id, [0, message.log_time, message.log_time])
        entry[0] += 1
        entry[1] = min(entry[1], message.log_time)
        entry[2] = max(entry[2], message.log_time)
    if scan.truncated:
        _warn_truncated(path, scan, sum(c[0] for c in counts.values()))
    topics = []
    for channel_id, channel in scan.channels.items():
        schema = scan.schemas.get(channel.schema_id)
        n, start, end = counts.get(channel_id, (0, None, None))
        topics.append(TopicStats(channel.topic, schema.name if schema else "", n, start, end))
    return LogInfo(path, tuple(sorted(topics, key=lambda t: t.topic)), False, scan.truncated,
                   tuple(scan.attachments), scan.metadata)


@dataclass(frozen=True)
class DecodedMessage:
    topic: str
    schema: str
    log_time_ns: int
    publish_time_ns: int
    message: Any
    """A protobuf message, or the parsed JSON for JSON channels."""


def iter_decoded(path: str | Path, topics: list[str] | None = None,
                 metadata: dict[str, dict[str, str]] | None = None,
                 attachments: dict[str, bytes] | None = None) -> Iterator[DecodedMessage]:
    """Every message (of `topics`, when given) decoded with the schema stored in the file, in
    log-time order. `metadata`, when given, receives the file's metadata records;
    `attachments`, when given, the attached files (name -> contents)."""
    path = Path(path)
    with _open(path) as stream:
        reader = _indexed_reader(path, stream)
        if reader is not None:
            yield from _decoded_from_summary(path, reader, topics, metadata, attachments)
            return
        yield from _decoded_from_scan(path, stream, topics, metadata, attachments)


def _decoded_from_summary(path: Path, reader: SeekingReader, topics, metadata,
                          attachments=None) -> Iterator[DecodedMessage]:
    """The messages through the summary's indexes; InputError where a record is damaged."""
    count = 0
    try:
        if metadata is not None:
            metadata.update({m.name: dict(m.metadata) for m in reader.iter_metadata()})
        if attachments is not None:
            attachments.update({a.name: bytes(a.data) for a in reader.iter_attachments()})
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics, log_time_order=True):
            count += 1
            yield DecodedMessage(channel.topic, schema.name if schema else "", message.log_time,
                                 message.publish_time, decoded)
    except _DAMAGE_ERRORS as exc:
        raise InputError(path, f"damaged MCAP after {count} readable messages ({_reason(exc)})") from None


def _decoded_from_scan(path: Path, stream: IO[bytes], topics, metadata,
                       attachments=None) -> Iterator[DecodedMessage]:
    scan = _Scan()
    factories = decoder_factories()
    decoders: dict[int, Callable[[bytes], Any]] = {}
    decoded: list[DecodedMessage] = []
    for channel, message in _scan(stream, scan):
        if topics is not None and channel.topic not in topics:
            continue
        schema = scan.schemas.get(channel.schema_id)
        if channel.id not in decoders:
            decoder = next((d for f in factories if (d := f.decoder_for(channel.message_encoding, schema))), None)
            if decoder is None:
                raise InputError(path, f"{channel.topic}: no decoder for message encoding {channel.message_encoding!r}")
            decoders[channel.id] = decoder
        try:
            message_decoded = decoders[channel.id](message.data)
        except _DAMAGE_ERRORS as exc:
            raise InputError(path, f"damaged MCAP: a {channel.topic} message does not decode "
                                   f"({_reason(exc)})") from None
        decoded.append(DecodedMessage(channel.topic, schema.name if schema else "", message.log_time,
                                      message.publish_time, message_decoded))
    if scan.truncated:
        _warn_truncated(path, scan, len(decoded))
    if metadata is not None:
        metadata.update(scan.metadata)
    if attachments is not None:
        attachments.update(scan.attachment_data)
    decoded.sort(key=lambda m: m.log_time_ns)
    yield from decoded


# ---------------------------------------------------------------------------
# the CSV files again


def export_csvs(path: str | Path, out_dir: str | Path) -> list[Path]:
    """The CSV outputs of the run that wrote the log, as it wrote them, in a run folder
    of `replay` (skygraph.rundir.RunFolder: refused when it holds the log or another
    command's files; manifest.json lists them): those of
    `skygraph track` (export_track_csvs, and its QC files: export_track_qc) or of
    `skygraph park` (export_park_csvs). An OSError while writing (a full disk, a
    read-only folder) is an OutputError naming what was written before it
    (`partial` when anything was)."""
    from skygraph.rundir import LOCK, MANIFEST, RunFolder

    path, out = Path(path), Path(out_dir)
    # Everything is read before DIR is touched: a damaged log leaves no files.
    messages, metadata, attachments = _read_whole(path)
    before = _file_identities(out)
    try:
        # DIR is a run folder of its own: never the log's (which it would overwrite), never another run's.
        with RunFolder(out, "replay", {"log": path}) as folder:
            written = _export(path, messages, metadata, attachments, out)
            for file in written:
                folder.wrote(file.name, partial=file.suffix in (".csv", ".tum")
                             and file.read_text(encoding="utf-8").startswith(PARTIAL_PREFIX))
        return written
    except OSError as exc:
        changed = sorted(name for name, identity in _file_identities(out).items()
                         if before.get(name) != identity and name not in (LOCK, MANIFEST))
        note = f"wrote {', '.join(changed)} before it" if changed else "nothing written"
        raise OutputError.from_os_error(exc, partial=bool(changed), path=out, note=note) from None


def _file_identities(directory: Path) -> dict[str, tuple[int, int, int]]:
    """name -> (inode, size, mtime ns) of the files in `directory` ({} when it is none):
    every file written is moved into place under a new inode, so it shows as changed."""
    try:
        entries = list(directory.iterdir())
    except OSError:
        return {}
    identities = {}
    for entry in entries:
        try:
            st = entry.stat()
        except OSError:
            continue
        identities[entry.name] = (st.st_ino, st.st_size, st.st_mtime_ns)
    return identities


def _read_whole(path: Path):
    """(messages, metadata, attachments) of the whole log; InputError saying nothing was exported."""
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    try:
        messages = list(iter_decoded(path, metadata=metadata, attachments=attachments))
    except InputError as exc:
        raise InputError(exc.source, f"{exc.message}; nothing exported") from None
    if RUN_METADATA not in metadata and PARK_METADATA not in metadata:
        raise InputError(path, f"not a skygraph track or park log (no {RUN_METADATA!r} or {PARK_METADATA!r} "
                               "metadata record)")
    return messages, metadata, attachments


def _export(path: Path, messages, metadata, attachments, out_dir: Path) -> list[Path]:
    if RUN_METADATA in metadata:
        written = export_track_csvs(path, messages, metadata, out_dir)
        written += export_track_qc(path, attachments, out_dir)
    else:
        written = export_park_csvs(path, messages, out_dir)
    end = metadata.get(END_METADATA, {})
    if end.get("partial") == "true":
        # As the run marked them: `# partial: <why>` first, the why its end record keeps.
        for file in written:
            if file.suffix in (".csv", ".tum"):
                mark_partial(file, end.get("reason") or "interrupted")
    return written


def export_track_csvs(path: Path, messages: list[DecodedMessage], metadata: dict[str, dict[str, str]],
                      out_dir: str | Path) -> list[Path]:
    """camera.csv, <target>.csv and <target>.tum from a `skygraph track` log's messages.

    Rows come from the pose topics; the frame index, the time from the first frame and the
    per-axis sigmas from /diagnostics/frame of the same log time. A frame whose diagnostics
    are missing (cut off at the end of a truncated file) is left out, with a warning."""
    out = Path(out_dir)
    try:
        targets = [str(name) for name in json.loads(metadata[RUN_METADATA]["targets"])]
    except (KeyError, ValueError, TypeError):
        raise InputError(path, f"{RUN_METADATA} metadata: expected a JSON list of target names "
                               "under 'targets'") from None

    diagnostics = {m.log_time_ns: m.message for m in messages if m.topic == TOPIC_DIAGNOSTICS}
    pose_topics = {TOPIC_CAMERA_POSE: None, **{equipment_pose_topic(name): name for name in targets}}
    rows: dict[str | None, list[tuple[dict, Any]]] = {key: [] for key in pose_topics.values()}
    orphans = 0
    for m in messages:
        if m.topic in pose_topics:
            frame = diagnostics.get(m.log_time_ns)
            if frame is None:
                orphans += 1
                continue
            rows[pose_topics[m.topic]].append((frame, m.message.pose))
    if orphans:
        warn(f"{path}: {orphans} pose messages without their frame's diagnostics left out (the file was cut short)")

    out.mkdir(parents=True, exist_ok=True)
    written = [out / "camera.csv"]
    write_csv(written[0], CAMERA_COLUMNS, (
        (frame["stamp_ns"] * 1e-9, int(frame["frame"]), p.position.x, p.position.y, p.position.z,
         p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)
        for frame, p in rows[None]))
    for name in targets:
        found = rows[name]
        t_s = np.array([frame["stamp_ns"] * 1e-9 for frame, _ in found])
        frames = [int(frame["frame"]) for frame, _ in found]
        position = np.array([[p.position.x, p.position.y, p.position.z] for _, p in found]).reshape(-1, 3)
        std = np.array([_std(frame, name) for frame, _ in found]).reshape(-1, 3)
        write_target_csv(out / f"{name}.csv", t_s, frames, position, std)
        write_tum(out / f"{name}.tum", t_s, position)
        written += [out / f"{name}.csv", out / f"{name}.tum"]
    features = _feature_rows(messages)
    if features:
        write_csv(out / "features.csv", FEATURE_COLUMNS, features)
        written.append(out / "features.csv")
    return written


def export_track_qc(path: Path, attachments: dict[str, bytes], out_dir: str | Path) -> list[Path]:
    """The run's QC files (<target>_passes.csv, <target>_speed.csv, qc.json) from the
    <target>.csv files export_track_csvs wrote in `out_dir`, by the run's own
    skygraph.paving.qc.write_qc with its default options, for the targets of the
    site.yaml the log carries (their kind and working_width): the run's files again.
    [] with a warning for a log without site.yaml attached."""
    from skygraph.paving.qc import QC_FILE, passes_file, speed_file, write_qc

    site_yaml = attachments.get("site.yaml")
    if site_yaml is None:
        warn(f"{path}: no site.yaml attached (the targets' kind and working width): no QC files written")
        return []
    out = Path(out_dir)
    written = []
    for result in write_qc(out, _qc_site(path, site_yaml)):
        name = result.target.name
        written += ([out / passes_file(name)] if result.pass_map is not None else []) + (
            [out / speed_file(name)] if result.speed is not None else [])
    return written + [out / QC_FILE]


def _qc_site(path: Path, site_yaml: bytes):
    """The Site QC reads (its targets: name, kind, working width) from the attached
    site.yaml, each target checked as site.yaml's own loader checks it; the feature
    markers and the dictionary, which QC does not use, are not read."""
    import yaml

    from skygraph.config.files import validate_file
    from skygraph.config.site import TargetFile
    from skygraph.frontend.types import Site, Target

    source = Path(f"{path}:site.yaml")
    try:
        data = yaml.safe_load(site_yaml.decode("utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise InputError(source, f"attached site.yaml unreadable ({_reason(exc)})") from None
    entries = data.get("targets") if isinstance(data, dict) else None
    size = data.get("marker_size") if isinstance(data, dict) else None
    if not isinstance(entries, list) or not isinstance(size, (int, float)) or not size > 0:
        raise InputError(source, "attached site.yaml: expected a mapping with marker_size and a list of targets")
    targets = []
    for i, entry in enumerate(entries):
        t = validate_file(TargetFile, entry, source)
        targets.append(Target(t.name, t.marker_id, t.marker_height, float(t.marker_size or size), t.kind,
                              t.working_width))
    return Site(str(data.get("dictionary")), float(size), (), tuple(targets))


def _feature_rows(messages: list[DecodedMessage]) -> list[tuple]:
    """features.csv's rows from the last /map/markers update, the entities the method
    estimated (metadata source=estimate: the smoother's whole-flight markers); [] when
    the method estimated none."""
    maps = [m.message for m in messages if m.topic == TOPIC_MAP]
    if not maps:
        return []
    rows = []
    for entity in maps[-1].entities:
        meta = {kv.key: kv.value for kv in entity.metadata}
        if meta.get("source") != "estimate" or not entity.cubes:
            continue
        q = entity.cubes[0].pose.orientation
        std = [math.nan if v is None else v for v in json.loads(meta["std_m"])]
        rows.append((int(entity.id.split("/")[-1]), *json.loads(meta["site_t_marker"]), 2 * math.atan2(q.z, q.w),
                     *std, *json.loads(meta["survey_site_t_marker"]), int(meta["frames_seen"])))
    return sorted(rows)


def export_park_csvs(path: Path, messages: list[DecodedMessage], out_dir: str | Path) -> list[Path]:
    """spots.csv, vehicle.csv and distances.csv from a `skygraph park` log's messages.

    The car and the distances are those /diagnostics/frame keeps for each frame (the
    method's own numbers, in the park's row order); the spots are the rows of the last
    /map/parking_spots update, the whole run's map that the log's end writes. A log cut
    short before its end has no final map: spots.csv is then the last map shown, without
    frames_seen, and a warning says so."""
    out = Path(out_dir)
    frames = [m.message for m in messages if m.topic == TOPIC_DIAGNOSTICS]
    vehicle_rows, distance_rows = [], []
    with_distances = 0
    for frame in frames:
        t_s, index = int(frame["stamp_ns"]) * 1e-9, int(frame["frame"])
        car = frame.get("vehicle")
        if car is not None:
            vehicle_rows.append((t_s, index, float(car["x"]), float(car["y"]), float(car["yaw"])))
        if "distances" in frame:
            with_distances += 1
            distance_rows += [(t_s, index, int(spot), int(corner), float(d), math.nan if std is None else float(std),
                               int(seen)) for spot, corner, d, std, seen in frame["distances"]]
    maps = [m.message for m in messages if m.topic == TOPIC_SPOTS]
    spot_rows = [] if not maps else _spot_rows(path, maps[-1])
    if any(len(row) < len(SPOT_COLUMNS) for row in spot_rows):
        warn(f"{path}: the log ends before the run's final spot map: spots.csv is the last map shown, without "
             "frames_seen")
        spot_rows = [(*row, *[None] * (len(SPOT_COLUMNS) - len(row))) for row in spot_rows]

    out.mkdir(parents=True, exist_ok=True)
    written = [out / "spots.csv", out / "vehicle.csv"]
    write_csv(written[0], SPOT_COLUMNS, spot_rows)
    write_csv(written[1], VEHICLE_COLUMNS, vehicle_rows)
    if frames and not with_distances:
        warn(f"{path}: written before park logs kept the distances in /diagnostics/frame: no distances.csv")
    else:
        write_csv(out / "distances.csv", DISTANCE_COLUMNS, distance_rows)
        written.append(out / "distances.csv")
    return written


def _spot_rows(path: Path, update) -> list[tuple]:
    """(spot_id, corner, x, y[, frames_seen]) rows of a /map/parking_spots SceneUpdate."""
    rows = []
    for entity in update.entities:
        kept = {item.key: item.value for item in entity.metadata}
        if not entity.id.startswith("spot/") or "rows" not in kept:
            raise InputError(path, f"{TOPIC_SPOTS}: expected entities spot/<id> with their corner rows, got "
                                   f"{entity.id!r}")
        spot_id = int(entity.id.removeprefix("spot/"))
        for corner, x, y, *seen in json.loads(kept["rows"]):
            rows.append((spot_id, int(corner), float(x), float(y), *(int(n) for n in seen)))
    return rows


def _std(frame: dict, name: str) -> list[float]:
    std = frame.get("targets", {}).get(name, {}).get("std_m")
    return [float("nan")] * 3 if std is None else [float(v) for v in std]
