"""The rules that turn a solve's numbers into its status, and the words of its reason.

Every smoother (batch, chunked, online, parking) reports how it ended as one of
skygraph.estimation.types' statuses with a reason a user can act on. The rules
that demote a solve that ran are here, once:

- DEGENERATE when covariance recovery fails (the geometry leaves a state
  free), or when a camera's rotation std exceeds
  SmootherOptions.max_camera_rotation_std_rad (too few or too close feature
  markers to fix its attitude): `covariance_failure`, `attitude_failure`;
- FAILED when the median corner residual exceeds max_median_residual_sigma
  sigmas (a wrong local minimum, or data that contradict each other):
  `median_residual_failure`;
- NO_DATA before any solve: `NO_SITE_MARKER`, `NO_FEATURE_MARKER`.

A flight solved in parts reports its worst part's status (`worst_status`).
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from skygraph.estimation.types import CONVERGED, DEGENERATE, FAILED, MAX_ITERATIONS, NO_DATA, CameraState

NO_SITE_MARKER = "no frame shows a marker of the site"
"""NO_DATA's reason when no detection is of a marker the site knows."""
NO_FEATURE_MARKER = "no feature marker seen in any frame: nothing ties the cameras to the site frame"
"""NO_DATA's reason when only targets are seen."""

PAVING_SUSPECTS = "inconsistent data (the survey, the camera model or marker ids)"
"""What a paving flight's residuals may contradict."""

_SEVERITY = {CONVERGED: 0, MAX_ITERATIONS: 1, DEGENERATE: 2, FAILED: 3, NO_DATA: 4}


def worst_status(statuses: Iterable[str]) -> str:
    """The most severe of `statuses`: CONVERGED < MAX_ITERATIONS < DEGENERATE <
    FAILED < NO_DATA (the first of equals)."""
    return max(statuses, key=_SEVERITY.get)


def first_line(error: Exception) -> str:
    """An exception's message up to its first line break (its type's name when empty)."""
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


def first_sentence(error: Exception) -> str:
    """An exception's message, whitespace joined, up to its first full stop (gtsam's
    messages name keys over two lines); its type's name when empty."""
    text = " ".join(str(error).split())
    if not text:
        return type(error).__name__
    return text.split(". ")[0].rstrip(".")


def covariance_failure(error_text: str, feature_markers_seen: int | None = None, frame: int | None = None) -> str:
    """DEGENERATE's reason when covariance recovery failed with `error_text`;
    `feature_markers_seen` and `frame` (where it failed) are named when given."""
    where = "" if frame is None else f" at frame {frame}"
    reason = f"covariance recovery failed{where} ({error_text}): the geometry leaves a state free"
    return reason if feature_markers_seen is None else f"{reason} ({feature_markers_seen} feature markers seen)"


def attitude_failure(cameras: Sequence[CameraState], max_rotation_std_rad: float,
                     feature_markers_seen: int) -> str | None:
    """DEGENERATE's reason when the camera with the largest rotation std (each
    with a covariance) exceeds `max_rotation_std_rad`; None when every camera is
    within it, or there is none."""
    if not cameras:
        return None
    weakest = max(cameras, key=lambda c: float(np.max(c.rotation_std_rad)))
    worst = float(np.max(weakest.rotation_std_rad))
    if not worst > max_rotation_std_rad:
        return None
    return (f"camera rotation std {worst:.3g} rad at frame {weakest.frame} exceeds {max_rotation_std_rad:g} rad: "
            f"too few or too close feature markers ({feature_markers_seen} feature markers seen) to fix the "
            f"camera's attitude")


def median_residual_failure(sigmas: np.ndarray, max_median_sigma: float, when: str,
                            explanation: str = f"a wrong local minimum or {PAVING_SUSPECTS}") -> str | None:
    """FAILED's reason when the median of `sigmas` (corner residuals in sigmas)
    exceeds `max_median_sigma`; None otherwise. `when` says at which estimates
    (e.g. "after 7 iterations"), `explanation` what may be wrong."""
    median = float(np.median(sigmas))
    if not median > max_median_sigma:
        return None
    return f"median corner residual {median:.3g} sigmas {when}: {explanation}"
