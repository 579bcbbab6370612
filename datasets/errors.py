"""The error a loader raises for a file it cannot use."""

from __future__ import annotations

from pathlib import Path


class DataFileError(ValueError):
    """A recorded-flight file (video, telemetry, GPS log) that cannot be used.

    The CLI prints it as `skygraph: error: SOURCE: MESSAGE`.
    """

    def __init__(self, source: str | Path, message: str):
        self.source = str(source)
        self.message = message
        super().__init__(f"{self.source}: {message}")
