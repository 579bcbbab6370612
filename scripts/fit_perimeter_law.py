"""Fit the parking thesis's Equation 3.1, m_px = a / h^b, to perimeter-versus-height samples (its Appendix A.1).

    .venv/bin/python scripts/fit_perimeter_law.py samples.csv --out law.json
    .venv/bin/python scripts/fit_perimeter_law.py --simulate --width 960 --out law.json
    .venv/bin/skygraph park VIDEO ... --perimeter-law law.json

samples.csv has a header `height,perimeter_px` (or `height_m,perimeter_px`):
the camera's distance to the roof marker's plane in metres, and the marker's
perimeter in undistorted pixels of the video (what `skygraph park` measures).
The fit is least squares on the perimeters (skygraph.frontend.vehicle_pose.fit_perimeter_law),
R^2 on the perimeters too. The thesis found a = 6978.9, b = 1.012 for its camera
and marker; an ideal pinhole has a = 4 * marker_size * f_px, b = 1.

--simulate makes the samples for our camera: the parking simulator's 4K,
55 degree camera (scaled to --width) hovering at each of --heights over the car,
the roof marker detected as `skygraph park` does, the true height
from the simulator's truth. It prints the fit beside the pinhole's law.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from skygraph.frontend.vehicle_pose import PerimeterLaw, fit_perimeter_law  # noqa: E402

THESIS = {"a": 6978.9, "b": 1.012}


def read_samples(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with path.open(newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    if not rows:
        raise SystemExit(f"{path}: empty file (expected a header height,perimeter_px)")
    header = [h.strip() for h in rows[0]]
    height_col = next((header.index(h) for h in ("height", "height_m") if h in header), None)
    if height_col is None or "perimeter_px" not in header:
        raise SystemExit(f"{path}: expected columns height (or height_m) and perimeter_px, got {','.join(header)}")
    perimeter_col = header.index("perimeter_px")
    heights, perimeters = [], []
    for line_no, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        try:
            heights.append(float(row[height_col]))
            perimeters.append(float(row[perimeter_col]))
        except (ValueError, IndexError):
            raise SystemExit(f"{path}: line {line_no}: expected two numbers, got {','.join(row)}") from None
    return np.array(heights), np.array(perimeters)


def simulate_samples(width_px: int, heights_m: list[float], seed: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """(heights above the marker, perimeters, the camera and marker) from single hover frames."""
    from skygraph.datasets.parking import ParkingConfig, simulate_parking
    from skygraph.frontend.markers import DetectorConfig, MarkerDetector
    from skygraph.frontend.vehicle_pose import marker_perimeter_px
    from skygraph.simulation import camera_model

    heights, perimeters = [], []
    camera = None
    for altitude in heights_m:
        flight = simulate_parking(ParkingConfig(seed=seed, width_px=width_px, frames=1, altitude_m=altitude,
                                                hover_jitter_deg=0.0, altitude_wander_m=0.0))
        camera = camera_model(flight.reported_camera)
        vehicle = flight.vehicle
        image = flight.render_frame(0)
        detector = MarkerDetector(DetectorConfig(vehicle.dictionary), camera)
        marker = detector.detect(image, known_ids=[vehicle.marker_id]).by_id().get(vehicle.marker_id)
        if marker is None:
            print(f"  {altitude:5.1f} m: roof marker not found", file=sys.stderr)
            continue
        heights.append(float(flight.map_T_cam[0][2, 3]) - vehicle.marker_height_m)
        perimeters.append(marker_perimeter_px(marker, camera))
        print(f"  {altitude:5.1f} m: h = {heights[-1]:.3f} m above the marker, perimeter {perimeters[-1]:.2f} px",
              file=sys.stderr)
    info = {"width_px": width_px, "focal_px": None if camera is None else math.sqrt(camera.fx * camera.fy),
            "marker_size_m": flight.vehicle.marker_size_m}
    return np.array(heights), np.array(perimeters), info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("samples", nargs="?", type=Path, help="CSV with height,perimeter_px")
    parser.add_argument("--simulate", action="store_true", help="make the samples with the parking simulator")
    parser.add_argument("--width", type=int, default=960, help="--simulate: image width (default 960)")
    parser.add_argument("--heights", default="12,15,18,21,22,24,27,30,35,40",
                        help="--simulate: drone altitudes, metres (default 12..40)")
    parser.add_argument("--seed", type=int, default=0, help="--simulate: the lot's seed")
    parser.add_argument("--out", type=Path, help="write a, b, r2 (and the samples) as JSON for skygraph park")
    args = parser.parse_args(argv)
    if (args.samples is None) == (not args.simulate):
        parser.error("give a samples CSV or --simulate (one of them)")

    info: dict = {}
    if args.simulate:
        heights_m = [float(h) for h in args.heights.split(",") if h.strip()]
        heights, perimeters, info = simulate_samples(args.width, heights_m, args.seed)
    else:
        heights, perimeters = read_samples(args.samples)
    try:
        law = fit_perimeter_law(heights, perimeters)
    except ValueError as exc:
        raise SystemExit(f"fit: {exc}") from None
    residual = perimeters - law.a / heights ** law.b
    print(f"m_px = {law.a:.1f} / h^{law.b:.4f}   R^2 = {law.r2:.6f}   ({len(heights)} samples, "
          f"perimeter residual rms {np.sqrt(np.mean(residual ** 2)):.3f} px)")
    print(f"thesis (its camera and marker): m_px = {THESIS['a']} / h^{THESIS['b']}")
    record = {"a": law.a, "b": law.b, "r2": law.r2, "samples": len(heights),
              "residual_rms_px": float(np.sqrt(np.mean(residual ** 2))), "thesis": THESIS,
              "height_m": heights.tolist(), "perimeter_px": perimeters.tolist()}
    if info.get("focal_px"):
        pinhole = 4 * info["marker_size_m"] * info["focal_px"]
        print(f"ideal pinhole (f = {info['focal_px']:.1f} px, marker {info['marker_size_m']} m): "
              f"m_px = {pinhole:.1f} / h")
        record["pinhole_a"] = pinhole
        record["simulated"] = info
        heights_used = ", ".join(f"{h:.1f}" for h in heights)
        record["note"] = f"simulated hover frames at {heights_used} m above the marker"
    if args.out:
        args.out.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
