"""Where a rolling shutter images a point: at its own row's time.

A frame of time t_s exposes image row v (distorted pixels, pixel centres at whole
numbers, 0 the top row) at t_s + v / height x readout (PinholeCamera.row_delay_s),
so a point moving relative to the camera is imaged where the projection at that
instant puts it, and the row it lands in sets the instant: the fixed point of
v = project(t_s + delay(v)). Iterating it contracts by the image's motion in rows
per row's delay (about 0.01 for 1000 px/s at a 30 ms 4K readout), so a few
iterations reach machine precision. The row is taken as continuous (the point's
own v, as Kalibr's line delay x row does), not rounded to the row whose pixels
hold it: the two differ by less than half a row's delay.

The renderer (skygraph.datasets.render, PlanarRenderer.render_rolling) draws the
same geometry, so detected corners agree with this to the renderer's accuracy.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from skygraph.datasets.scene import PinholeCamera, invert

#: Site points: fixed (N x 3), or a function of time giving them (moving with a rig).
SitePoints = np.ndarray | Callable[[float], np.ndarray]


def rolling_projection(camera: PinholeCamera, site_points: SitePoints, site_T_cam_at: Callable[[float], np.ndarray],
                       t_s: float, tol_px: float = 1e-7, max_iterations: int = 50) -> np.ndarray:
    """N x 2 distorted pixels where the frame of time t_s images N site points, each
    at its own row's time t_s + camera.row_delay_s(v) (camera.readout_time_s; 0 is
    the global shutter's cv2.projectPoints at t_s). Points that cannot converge (an
    image moving a row or more per row's delay) raise ValueError."""
    points_at = site_points if callable(site_points) else _fixed(site_points)
    uv = camera.project(points_at(t_s), invert(site_T_cam_at(t_s)))
    if camera.readout_time_s == 0:
        return uv
    for _ in range(max_iterations):
        times = t_s + camera.row_delay_s(uv[:, 1])
        moved = np.array([camera.project(points_at(float(t))[i], invert(site_T_cam_at(float(t))))[0]
                          for i, t in enumerate(times)])
        step = float(np.max(np.abs(moved[:, 1] - uv[:, 1]))) if len(uv) else 0.0
        uv = moved
        if step <= tol_px:
            return uv
    raise ValueError(f"rolling projection: the row time did not converge in {max_iterations} iterations "
                     f"(last step {step:.3g} px); the image moves too fast for a {camera.readout_time_s} s readout")


def _fixed(site_points) -> Callable[[float], np.ndarray]:
    points = np.asarray(site_points, dtype=np.float64).reshape(-1, 3)
    return lambda t_s: points
