"""`skygraph replay`: what a run.mcap holds, and the CSV outputs written again from it."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "print an MCAP log's topics and export its CSVs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Print each topic of an MCAP log (as skygraph track and park write DIR/run.mcap) with its message "
        "count, schema and log-time range, read from the file's summary (or by scanning a file without one, "
        "e.g. from a killed run). --export writes the run's CSV outputs again from the log alone, equal to "
        "the files the run wrote: camera.csv, <target>.csv and <target>.tum of track (with its QC files, "
        "<target>_passes.csv, <target>_speed.csv and qc.json, computed again from them and the site.yaml the log "
        "carries), spots.csv, vehicle.csv and distances.csv of park. A damaged log (a CRC that does not match, "
        "a record that does not decode) is an error, and nothing is exported from it."
    )
    parser.add_argument("log", metavar="run.mcap", type=Path, help="the MCAP log")
    parser.add_argument("--export", metavar="DIR", type=Path,
                        help="write the run's CSV outputs (track: camera.csv, <target>.csv, <target>.tum and the QC "
                             "files; park: spots.csv, vehicle.csv, distances.csv) into DIR (created if missing)")


def run(args: argparse.Namespace) -> int:
    from skygraph.errors import InputError
    from skygraph.logs.replay import export_csvs, read_info

    if args.export is not None and args.export.exists() and not args.export.is_dir():
        raise InputError(args.export, "exists and is not a directory")
    info = read_info(args.log)
    print(format_info(info))
    if args.export is not None:
        written = export_csvs(args.log, args.export)
        print(f"wrote {len(written)} files to {args.export}: {', '.join(p.name for p in written)}")
    return 0


def format_info(info) -> str:
    from datetime import datetime, timezone

    span = info.time_range_ns
    head = f"{info.path}: {info.message_count} messages on {len(info.topics)} topics"
    if span is not None:
        head += f", log time {span[0] * 1e-9:.6f} s to {span[1] * 1e-9:.6f} s ({(span[1] - span[0]) * 1e-9:.3f} s)"
        if span[0] >= 10**18:  # an absolute base time was given: say when, too
            when = datetime.fromtimestamp(span[0] // 10**9, timezone.utc).replace(microsecond=span[0] % 10**9 // 1000)
            head += f", from {when.isoformat(timespec='milliseconds')}"
    head += "; read from the summary" if info.indexed else "; scanned (no summary)"
    if info.truncated:
        head += ", TRUNCATED"
    lines = [head]
    if info.attachments:
        lines.append(f"attachments: {', '.join(info.attachments)}")
    if info.metadata:
        lines.append(f"metadata: {', '.join(info.metadata)}")
    width_topic = max([len("topic")] + [len(t.topic) for t in info.topics])
    width_schema = max([len("schema")] + [len(t.schema) for t in info.topics])
    def row(topic, schema, count, start, end) -> str:
        return f"{topic:<{width_topic}}  {schema:<{width_schema}}  {count:>8}  {start:>17}  {end:>17}"

    lines.append(row("topic", "schema", "messages", "start_s", "end_s"))
    for t in info.topics:
        start = f"{t.start_ns * 1e-9:.6f}" if t.start_ns is not None else "-"
        end = f"{t.end_ns * 1e-9:.6f}" if t.end_ns is not None else "-"
        lines.append(row(t.topic, t.schema, t.message_count, start, end))
    return "\n".join(lines)
