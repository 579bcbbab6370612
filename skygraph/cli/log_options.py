"""The --log-* options of the commands that write run.mcap (track, park, batch)."""

from __future__ import annotations

import argparse

from skygraph.logs.base import LogSettings, log_settings_from_options, parse_start_time_ns

RUN_MCAP_GROUP = ("run.mcap", "the MCAP log (Foxglove, Lichtblick, Rerun) written to DIR/run.mcap")
"""Title and description of the options' group in --help."""


def add_log_arguments(parser: argparse.ArgumentParser, start_time: bool = True) -> None:
    """The --log-* options, in a group of their own; without `start_time`, no
    --log-start-time (batch takes it per flight)."""
    add_log_options(parser.add_argument_group(*RUN_MCAP_GROUP), start_time)


def add_log_options(container, start_time: bool = True) -> None:
    """The --log-* options added to `container` (a parser or one of its groups)."""
    defaults = LogSettings()
    container.add_argument("--log-image-rate", metavar="HZ", type=float, default=defaults.image_rate_hz,
                           help=f"JPEG frames per second of video in the log, with their calibration and "
                                f"annotations (default {defaults.image_rate_hz:g}; 0: none)")
    container.add_argument("--log-image-width", metavar="PX", type=int, default=defaults.image_width_px,
                           help=f"logged frames are downscaled to at most this width (default "
                                f"{defaults.image_width_px})")
    if start_time:
        container.add_argument("--log-start-time", metavar="TIME",
                               help="absolute time of the first video frame, as ns since the Unix epoch or ISO 8601 "
                                    "with a time zone (2024-05-01T10:00:00Z), before 2262-04-11 (MCAP's log times are "
                                    "64-bit ns); default: log times count from the first frame")


def log_start_time_ns(args: argparse.Namespace) -> int | None:
    """--log-start-time in ns since the Unix epoch, None when not given; InputError when malformed."""
    return None if args.log_start_time is None else parse_start_time_ns(args.log_start_time)


def log_settings_from_args(args: argparse.Namespace) -> LogSettings:
    """LogSettings of the --log-* options; InputError naming a bad one."""
    return log_settings_from_options(args.log_image_rate, args.log_image_width, log_start_time_ns(args) or 0)
