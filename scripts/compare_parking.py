"""Both parking distance methods side by side on the same simulated parking flights.

    .venv/bin/python scripts/compare_parking.py             # the full experiment (about 40 min on 2 shared cores)
    .venv/bin/python scripts/compare_parking.py --quick     # one tiny flight (tests)
    .venv/bin/python scripts/compare_parking.py --resume    # reuse finished steps: rebuild the JSON and plots

Each case (hover or follow, 20 to 24 m, its own seed) is simulated once through
the real CLI (`skygraph simulate parking`), then parked by `--method scale` and
`--method smoother` on that same video, each `skygraph park` in its own
process (`--log-image-rate 0`: logged JPEGs are no part of either method).
The flights are the whole manoeuvre (standstill at the start, the drive along
the aisle and the turn into the spot, standstill parked), rendered at reduced
resolution and frame rate (960 px, 5 fps by default, see `settings` in the
JSON): the 4K thesis camera's roof marker is then 18 px a side instead of 72,
so the scale method's height from the perimeter is noisier than the thesis's,
not better.

Every distance row is judged against the truth as `skygraph evaluate` does
(spot corners matched after a rigid 2-D alignment, skygraph.estimation.parking.metrics),
pooled over the flights per method, and also split by mode (hover, follow) and
by the car's state in the frame (standstill: truth speed under 5 cm/s;
moving). Corner recall is per frame: of the spot corners the truth marks as
in view and not hidden by a car, the share with a row *seen* in that frame
(mapped-only rows do not count); precision: the share of seen rows whose
corner matched a truth corner.

Writes --out (results/compare_parking.json): settings, per case and method the
Table 3.1 bins, recall, precision, map corner error, calibration; pooled (and by
mode and by lot); the thesis's own figures; `targets` (the pooled ones), each with
`met` and the numbers it was judged on; `kind_targets`, issue 17's judged on
every lot kind and every flight kind (pooled over their flights); and
`case_targets`, the same on every flight. Plots beside it: results/compare_parking_cdf.png (|error| CDFs),
compare_parking_calibration.png (share of errors within k sigma against the
Gaussian), compare_parking_profile.png (signed error against distance).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skygraph.estimation.parking.metrics import (  # noqa: E402
    THESIS_TABLE_3_1, SpotTable, distance_calibration, distance_table, match_corners,
)
from skygraph.outputs import read_csv, write_json  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_methods import run_skygraph  # noqa: E402  (one child process, its own rusage)

METHODS = ("scale", "smoother")
STEP_RECORD = "step.json"
STANDSTILL_MPS = 0.05
"""A frame whose true car speed is below this counts as standstill."""


@dataclass(frozen=True)
class Case:
    mode: str
    """hover, follow, or follow_yaw (the drone turns with the car: the lot turns in the image)."""
    altitude_m: float
    seed: int
    lot: str = "open"
    """The painted spots (skygraph simulate parking --lot): open, closed, double or angled."""
    reverse: bool = False
    """The car backs into its spot."""

    @property
    def name(self) -> str:
        kind = ("" if self.lot == "open" else f"_{self.lot}") + ("_reverse" if self.reverse else "")
        return f"{self.mode}_{self.altitude_m:g}m_s{self.seed}{kind}"

    def flight_argv(self) -> list[str]:
        """The case's own `skygraph simulate parking` options."""
        argv = {"hover": [], "follow": ["--follow"], "follow_yaw": ["--follow", "--follow-yaw"]}[self.mode]
        argv += [] if self.lot == "open" else ["--lot", self.lot]
        return argv + (["--reverse"] if self.reverse else [])


#: Today's lot (spots open at the entrance) from a hovering and a following drone.
FULL_CASES = (Case("hover", 20, 1), Case("follow", 20, 2), Case("hover", 24, 3), Case("follow", 24, 4),
              Case("hover", 22, 5), Case("follow", 22, 6))
#: The lots and flights of issue 17: entrance lines, double lines, angled rows, a drone that turns with a
#: reversing car (`--kinds`).
KIND_CASES = (Case("hover", 22, 7, "closed"), Case("follow_yaw", 24, 8, "closed", reverse=True),
              Case("hover", 22, 9, "double"), Case("follow", 22, 10, "angled"),
              Case("follow_yaw", 22, 11, "open", reverse=True))
QUICK_CASES = (Case("hover", 22, 0),)


@dataclass(frozen=True)
class Settings:
    width_px: int
    fps: float
    frames: int | None
    """None: the whole manoeuvre."""

    def simulate_argv(self, case: Case, out: Path) -> list[str]:
        argv = ["simulate", "parking", "--out", str(out), "--seed", str(case.seed), "--altitude", f"{case.altitude_m:g}",
                "--width", str(self.width_px), "--fps", f"{self.fps:g}"]
        if self.frames is not None:
            argv += ["--frames", str(self.frames)]
        return argv + case.flight_argv()


def park_argv(flight: Path, out: Path, method: str) -> list[str]:
    return ["park", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--vehicle",
            str(flight / "vehicle.yaml"), "--method", method, "--log-image-rate", "0", "--out", str(out)]


# ---------------------------------------------------------------------------
# running steps


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT, check=False).stdout.strip()


def run_step(argv: list[str], out: Path, log_path: Path, resume: bool) -> dict:
    """`skygraph ARGV` in its own process (or, with `resume`, the record of the same
    finished step); the step's record: argv, returncode, wall and CPU seconds, commit."""
    record = out / STEP_RECORD
    if resume and record.is_file():
        data = json.loads(record.read_text())
        if data.get("argv") == argv and data.get("returncode") == 0:
            return {**data, "reused": True}
    if out.exists():
        shutil.rmtree(out)  # no stale file of an older run may be read as this one's
    step = run_skygraph(argv, log_path)
    data = {"argv": argv, "returncode": step.returncode, "wall_s": round(step.wall_s, 2),
            "cpu_s": round(step.cpu_s, 2), "commit": step.code}
    if step.returncode != 0:
        data["message"] = step.message
        return data
    out.mkdir(parents=True, exist_ok=True)
    write_json(record, data)
    return data


# ---------------------------------------------------------------------------
# judging one run


@dataclass(frozen=True)
class Rows:
    """Every distance row of one run that matched a truth corner and frame."""

    error_m: np.ndarray
    true_m: np.ndarray
    std_m: np.ndarray
    standstill: np.ndarray
    """The car's true speed in the row's frame is under STANDSTILL_MPS."""

    @staticmethod
    def concat(parts: list["Rows"]) -> "Rows":
        if not parts:
            return Rows(*(np.zeros(0) for _ in range(3)), np.zeros(0, dtype=bool))
        return Rows(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("error_m", "true_m", "std_m",
                                                                                  "standstill")))

    def where(self, keep: np.ndarray) -> "Rows":
        return Rows(self.error_m[keep], self.true_m[keep], self.std_m[keep], self.standstill[keep])


def _spots(path: Path) -> SpotTable:
    t = read_csv(path, ("spot_id", "corner", "x", "y"))
    return SpotTable(t["spot_id"].astype(np.int64), t["corner"].astype(np.int64), np.column_stack([t["x"], t["y"]]))


def truth_speed_mps(truth: Path) -> dict[int, float]:
    """The car's true speed per frame (central differences of truth/vehicle.csv)."""
    t = read_csv(truth / "vehicle.csv", ("t", "frame", "x", "y", "yaw"))
    xy = np.column_stack([t["x"], t["y"]])
    if len(xy) < 2:
        return {int(f): 0.0 for f in t["frame"]}
    speed = np.linalg.norm(np.gradient(xy, t["t"], axis=0), axis=1)
    return {int(f): float(s) for f, s in zip(t["frame"], speed)}


def judge_run(estimate: Path, truth: Path, tolerance_m: float = 0.10) -> tuple[Rows, dict]:
    """(the matched rows, the run's record: Table 3.1, calibration, recall, precision, map error)."""
    est_spots, truth_spots = _spots(estimate / "spots.csv"), _spots(truth / "spots.csv")
    match = match_corners(est_spots.xy, truth_spots.xy, tolerance_m)
    truth_of = match.truth_of()
    d = read_csv(estimate / "distances.csv", ("t", "frame", "spot_id", "corner", "distance", "std", "seen"))
    v = read_csv(truth / "vehicle.csv", ("t", "frame", "x", "y", "yaw"))
    truth_xy = {int(f): np.array([x, y]) for f, x, y in zip(v["frame"], v["x"], v["y"])}
    speed = truth_speed_mps(truth)
    est_index = est_spots.index()
    truth_row = np.array([truth_of.get(est_index.get((int(s), int(c)), -1), -1)
                          for s, c in zip(d["spot_id"], d["corner"])], dtype=np.int64)
    frames = d["frame"].astype(np.int64)
    usable = (truth_row >= 0) & np.isin(frames, list(truth_xy))
    car = np.array([truth_xy[int(f)] for f in frames[usable]]).reshape(-1, 2)
    true = np.linalg.norm(truth_spots.xy[truth_row[usable]] - car, axis=1)
    rows = Rows(d["distance"][usable] - true, true, d["std"][usable],
                np.array([speed[int(f)] < STANDSTILL_MPS for f in frames[usable]], dtype=bool))

    # Per-frame recall of the seen rows against the visible truth corners.
    vis = read_csv(truth / "spot_visibility.csv", ("frame", "spot_id", "corner", "visible"))
    truth_index = truth_spots.index()
    visible: dict[int, set[int]] = {}
    for f, s, c, on in zip(vis["frame"], vis["spot_id"], vis["corner"], vis["visible"]):
        if on and (int(s), int(c)) in truth_index:
            visible.setdefault(int(f), set()).add(truth_index[(int(s), int(c))])
    seen = d["seen"] == 1
    found: dict[int, set[int]] = {}
    for f, t in zip(frames[seen], truth_row[seen]):
        if t >= 0:
            found.setdefault(int(f), set()).add(int(t))
    # Any row, seen now or carried by the map: what the user gets a distance for.
    reported: dict[int, set[int]] = {}
    for f, t in zip(frames, truth_row):
        if t >= 0:
            reported.setdefault(int(f), set()).add(int(t))
    processed = set(int(f) for f in v["frame"]) & set(int(f) for f in frames)
    truth_visible = sum(len(visible.get(f, ())) for f in processed)
    recalled = sum(len(visible.get(f, set()) & found.get(f, set())) for f in processed)
    reported_visible = sum(len(visible.get(f, set()) & reported.get(f, set())) for f in processed)
    # The same without corners whose paint is worn through (truth paint 0): nothing in
    # the image marks them.
    t_spots = read_csv(truth / "spots.csv", ("spot_id", "corner", "x", "y", "paint"))
    painted = {truth_index[(int(s), int(c))] for s, c, p in zip(t_spots["spot_id"], t_spots["corner"], t_spots["paint"])
               if p > 0}
    painted_visible = sum(len(visible.get(f, set()) & painted) for f in processed)
    painted_recalled = sum(len(visible.get(f, set()) & painted & found.get(f, set())) for f in processed)
    causes = miss_causes(truth, truth_spots, visible, found, processed)
    map_error = np.linalg.norm(est_spots.xy[match.estimate_index] - truth_spots.xy[match.truth_index], axis=1)
    record = {
        **table_record(rows),
        "recall": recalled / truth_visible if truth_visible else None,
        "recall_counts": [int(recalled), int(truth_visible)],
        "recall_reported": reported_visible / truth_visible if truth_visible else None,
        "recall_reported_counts": [int(reported_visible), int(truth_visible)],
        "recall_painted": painted_recalled / painted_visible if painted_visible else None,
        "recall_painted_counts": [int(painted_recalled), int(painted_visible)],
        "precision": float(np.mean(truth_row[seen] >= 0)) if np.any(seen) else None,
        "map": {"corners": len(est_spots), "matched": int(len(match.estimate_index)),
                "error_rms_cm": _cm(np.sqrt(np.mean(map_error ** 2))) if len(map_error) else None,
                "error_max_cm": _cm(np.max(map_error)) if len(map_error) else None,
                "aligned_error_rms_cm": _cm(np.sqrt(np.mean(match.distance_m ** 2))) if len(map_error) else None,
                "aligned_error_max_cm": _cm(np.max(match.distance_m)) if len(map_error) else None},
        "rows_unmatched": int(np.sum(~usable)),
        "misses_by_cause": causes,
    }
    return rows, record


CAUSES = ("near_car", "at_border", "image_border", "worn_through", "worn", "other")


def miss_causes(truth: Path, truth_spots: SpotTable, visible: dict[int, set[int]], found: dict[int, set[int]],
                frames: set[int]) -> dict:
    """The visible truth corners, and those missed, by their likeliest cause (first that
    applies): within 0.6 m of the car's box, within 3 pixels of the image border (an
    edge needs picture on both its sides: a line there is cut by the border), within
    2 % of the image width of it, paint worn through (0), worn (paint under 0.5), other."""
    import cv2

    from skygraph.config import load_camera, load_vehicle
    from skygraph.outputs import read_camera_csv

    flight = truth.parent
    camera, vehicle = load_camera(flight / "camera.yaml"), load_vehicle(flight / "vehicle.yaml")
    _, cam_frames, cam_T = read_camera_csv(truth / "camera.csv")
    map_T_cam = {int(f): T for f, T in zip(cam_frames, cam_T)}
    v = read_csv(truth / "vehicle.csv", ("t", "frame", "x", "y", "yaw"))
    car = {int(f): (x, y, yaw) for f, x, y, yaw in zip(v["frame"], v["x"], v["y"], v["yaw"])}
    paint = read_csv(truth / "spots.csv", ("spot_id", "corner", "x", "y", "paint"))["paint"]
    border_px = 0.02 * camera.width_px
    counts = {c: [0, 0] for c in CAUSES}  # cause -> [missed, visible]
    for f in sorted(frames):
        seen = visible.get(f, set())
        if not seen or f not in map_T_cam or f not in car:
            continue
        idx = np.array(sorted(seen))
        cam_T_map = np.linalg.inv(map_T_cam[f])
        rvec, _ = cv2.Rodrigues(cam_T_map[:3, :3])
        points = np.column_stack([truth_spots.xy[idx], np.zeros(len(idx))])
        uv, _ = cv2.projectPoints(points, rvec, cam_T_map[:3, 3], camera.camera_matrix, camera.dist_coeffs)
        uv = uv.reshape(-1, 2)
        edge = np.minimum.reduce([uv[:, 0], uv[:, 1], camera.width_px - uv[:, 0], camera.height_px - uv[:, 1]])
        x, y, yaw = car[f]
        d = truth_spots.xy[idx] - (x, y)
        lx, ly = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1], -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        out_x = np.maximum.reduce([-vehicle.rear_overhang_m - lx, lx - (vehicle.length_m - vehicle.rear_overhang_m),
                                   np.zeros(len(idx))])
        out_y = np.maximum(np.abs(ly) - vehicle.width_m / 2, 0.0)
        near_car = np.hypot(out_x, out_y) < 0.6
        for k, i in enumerate(idx):
            cause = ("near_car" if near_car[k] else "at_border" if edge[k] < 3.0
                     else "image_border" if edge[k] < border_px else "worn_through" if paint[i] <= 0
                     else "worn" if paint[i] < 0.5 else "other")
            counts[cause][1] += 1
            counts[cause][0] += int(i not in found.get(f, set()))
    return {c: {"missed": m, "visible": n} for c, (m, n) in counts.items()}


def _cm(value) -> float | None:
    return None if value is None or not math.isfinite(value) else round(100.0 * float(value), 3)


def _share(value) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), 4)


def table_record(rows: Rows) -> dict:
    """Table 3.1 (cm, ARE %) and the calibration of one set of rows."""
    table = {}
    for b in distance_table(rows.error_m, rows.true_m, rows.std_m):
        table[f"{b.lo_m:g}-{b.hi_m:g} m"] = {"n": b.n, "mae_cm": _cm(b.mae_m), "mae_plus_1sigma_cm": _cm(b.mae_plus_1sigma_m),
                                             "rms_cm": _cm(b.rms_m),
                                             "are_pct": None if not math.isfinite(b.are_pct) else round(b.are_pct, 4)}
    near = rows.true_m <= 10.0
    has_std = near & np.isfinite(rows.std_m)
    calibration = None
    if np.any(has_std):
        c = distance_calibration(rows.error_m[has_std], rows.std_m[has_std])
        calibration = {"n": int(np.sum(has_std)), "within_1sigma": _share(c.within_1sigma),
                       "within_2sigma": _share(c.within_2sigma),
                       "median_std_cm": _cm(float(np.median(rows.std_m[has_std])))}
    return {"table": table, "calibration": calibration}


# ---------------------------------------------------------------------------
# targets


def issue_targets(pooled: dict) -> dict:
    smoother, scale = pooled["smoother"], pooled["scale"]
    s_bin, c_bin = smoother["table"]["0-10 m"], scale["table"]["0-10 m"]
    cal = smoother["calibration"] or {}
    recall = min((pooled[m]["recall"] for m in METHODS if pooled[m]["recall"] is not None), default=None)

    def judged(ok, **numbers) -> dict:
        return {"met": bool(ok) if ok is not None else None, **numbers}

    rms, rms_scale = s_bin["rms_cm"], c_bin["rms_cm"]
    within = cal.get("within_1sigma")
    return {
        "smoother_rms_0_10_le_2cm": judged(rms is not None and rms <= 2.0, rms_cm=rms),
        "smoother_rms_le_half_scale": judged(rms is not None and rms_scale is not None and rms <= 0.5 * rms_scale,
                                             rms_cm=rms, scale_rms_cm=rms_scale),
        "smoother_are_0_10_le_0.3pct": judged(s_bin["are_pct"] is not None and s_bin["are_pct"] <= 0.3,
                                              are_pct=s_bin["are_pct"]),
        "corner_recall_ge_95pct": judged(recall is not None and recall >= 0.95, recall=recall,
                                         recall_painted=pooled["smoother"].get("recall_painted"),
                                         recall_reported_smoother=pooled["smoother"].get("recall_reported"),
                                         note="per frame, seen rows only, of the corners the truth marks in view "
                                              "and not hidden by a car; the lower of the two methods' (the same "
                                              "pass 1); recall_painted leaves out corners whose paint is worn "
                                              "through; recall_reported_smoother counts the smoother's rows "
                                              "carried by the map too (a distance the user gets, not a detection), "
                                              "not used for the target"),
        "smoother_1sigma_in_60_76pct": judged(within is not None and 0.60 <= within <= 0.76, within_1sigma=within,
                                              within_2sigma=cal.get("within_2sigma")),
    }


def _checks(numbers: dict) -> dict:
    """Issue 17's targets on one set of figures (a flight's, or a kind's pooled)."""
    def at_most(value, limit):
        return value is not None and value <= limit

    return {
        "distance_rms_le_1cm": at_most(numbers["distance_rms_cm"], 1.0),
        "distance_rms_le_half_scale": numbers["scale_rms_cm"] is not None and
        at_most(numbers["distance_rms_cm"], 0.5 * numbers["scale_rms_cm"]),
        "are_le_0.2pct": at_most(numbers["are_pct"], 0.2),
        "precision_ge_99pct": numbers["precision"] is not None and numbers["precision"] >= 0.99,
        "recall_ge_95pct": numbers["recall"] is not None and numbers["recall"] >= 0.95,
        "map_corners_within_2cm": at_most(numbers["map_corner_max_cm"], 2.0),
        "map_corner_rms_le_1cm": at_most(numbers["map_corner_rms_cm"], 1.0),
        "sigma_1_in_60_76pct": numbers["within_1sigma"] is not None and 0.60 <= numbers["within_1sigma"] <= 0.76,
        "sigma_2_ge_90pct": numbers["within_2sigma"] is not None and numbers["within_2sigma"] >= 0.90,
    }


def kind_targets(per_case: dict, by_lot: dict, by_mode: dict) -> dict:
    """Issue 17's targets on every lot kind and every flight kind, each pooled over its
    flights: distances, calibration, recall (the lower method's) and precision (the
    lowest flight's) from the pools; map corners: the largest error of any of its
    flights and the RMS over all their matched corners (after each flight's rigid
    alignment)."""
    out = {}
    for axis, pools, key in (("lot", by_lot, "lot"), ("flight", by_mode, "mode")):
        for kind, pool_ in pools.items():
            cases = [c for c in per_case.values() if c[key] == kind and "smoother" in c["methods"]]
            if not cases or not pool_.get("smoother") or not pool_.get("scale"):
                continue
            smoother, scale = pool_["smoother"], pool_["scale"]
            maps = [c["methods"]["smoother"]["map"] for c in cases]
            matched = sum(m["matched"] for m in maps)
            rms = math.sqrt(sum(m["matched"] * m["aligned_error_rms_cm"] ** 2 for m in maps
                                if m.get("aligned_error_rms_cm") is not None) / matched) if matched else None
            recalls = [r for r in (smoother["recall"], scale["recall"]) if r is not None]
            cal = smoother["calibration"] or {}
            numbers = {"flights": len(cases), "distance_rms_cm": smoother["table"]["0-10 m"]["rms_cm"],
                       "scale_rms_cm": scale["table"]["0-10 m"]["rms_cm"],
                       "are_pct": smoother["table"]["0-10 m"]["are_pct"], "precision": smoother.get("precision_min"),
                       "recall": min(recalls) if recalls else None,
                       "map_corner_max_cm": max((m["aligned_error_max_cm"] for m in maps
                                                 if m.get("aligned_error_max_cm") is not None), default=None),
                       "map_corner_rms_cm": round(rms, 3) if rms is not None else None,
                       "within_1sigma": cal.get("within_1sigma"), "within_2sigma": cal.get("within_2sigma")}
            checks = _checks(numbers)
            out[f"{axis}:{kind}"] = {"met": all(checks.values()), "checks": checks, **numbers}
    per_check = {k: sum(c["checks"][k] for c in out.values()) for k in next(iter(out.values()))["checks"]} \
        if out else {}
    return {"all_met": bool(out) and all(c["met"] for c in out.values()), "kinds": len(out),
            "kinds_meeting_each": per_check, "kinds_judged": out}


def case_targets(per_case: dict) -> dict:
    """Issue 17's targets judged on every flight (each lot kind and flight kind): the
    smoother's 0-10 m distance RMS <= 1 cm and <= 0.5x the scale method's, ARE <= 0.2 %;
    per-frame precision >= 99 % (the smoother's seen rows) and recall >= 95 % (the lower
    method's); every map corner within 2 cm of its true inner corner and their RMS
    <= 1 cm (after the rigid 2-D alignment: the map frame's gauge is the car's first
    pose); 1 sigma holding 60-76 % of the distance errors, 2 sigma >= 90 %."""
    out = {}
    for name, case in per_case.items():
        smoother, scale = case["methods"].get("smoother"), case["methods"].get("scale")
        if not smoother or not scale:
            continue
        s_bin, c_bin = smoother["table"]["0-10 m"], scale["table"]["0-10 m"]
        cal = smoother["calibration"] or {}
        recalls = [r for r in (smoother["recall"], scale["recall"]) if r is not None]
        recall = min(recalls) if recalls else None
        numbers = {"distance_rms_cm": s_bin["rms_cm"], "scale_rms_cm": c_bin["rms_cm"], "are_pct": s_bin["are_pct"],
                   "precision": smoother["precision"], "recall": recall,
                   "map_corner_max_cm": smoother["map"].get("aligned_error_max_cm"),
                   "map_corner_rms_cm": smoother["map"].get("aligned_error_rms_cm"),
                   "within_1sigma": cal.get("within_1sigma"), "within_2sigma": cal.get("within_2sigma")}
        checks = _checks(numbers)
        out[name] = {"lot": case["lot"], "mode": case["mode"], "reverse": case["reverse"],
                     "met": all(checks.values()), "checks": checks, **numbers}
    per_check = {k: sum(c["checks"][k] for c in out.values()) for k in next(iter(out.values()))["checks"]} \
        if out else {}
    return {"all_met": bool(out) and all(c["met"] for c in out.values()), "flights": len(out),
            "flights_meeting_each": per_check, "cases": out}


def pool(runs: list[tuple[Rows, dict]]) -> dict:
    rows = Rows.concat([r for r, _ in runs])
    recalled = sum(rec["recall_counts"][0] for _, rec in runs)
    visible = sum(rec["recall_counts"][1] for _, rec in runs)
    record = table_record(rows)
    record["recall"] = recalled / visible if visible else None
    reported = [sum(rec["recall_reported_counts"][k] for _, rec in runs) for k in (0, 1)]
    record["recall_reported"] = reported[0] / reported[1] if reported[1] else None
    painted = [sum(rec["recall_painted_counts"][k] for _, rec in runs) for k in (0, 1)]
    record["recall_painted"] = painted[0] / painted[1] if painted[1] else None
    record["misses_by_cause"] = {c: {k: sum(rec["misses_by_cause"][c][k] for _, rec in runs) for k in ("missed", "visible")}
                                 for c in CAUSES}
    precisions = [rec["precision"] for _, rec in runs if rec["precision"] is not None]
    record["precision_min"] = min(precisions) if precisions else None
    maps = [rec["map"]["error_rms_cm"] for _, rec in runs if rec["map"]["error_rms_cm"] is not None]
    record["map_error_rms_cm_mean"] = round(float(np.mean(maps)), 3) if maps else None
    record["standstill"] = table_record(rows.where(rows.standstill))
    record["moving"] = table_record(rows.where(~rows.standstill))
    return record


# ---------------------------------------------------------------------------
# plots


def _finish(fig, ax, path: Path) -> str:
    """Grid, legend, save and close one plot; its file name."""
    import matplotlib.pyplot as plt

    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def plots(rows_by_method: dict[str, Rows], out_json: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stem = out_json.with_suffix("")
    written = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for method, rows in rows_by_method.items():
        e = np.sort(np.abs(rows.error_m[rows.true_m <= 10.0])) * 100
        if len(e):
            ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=f"{method} (n={len(e)})")
    ax.axvline(3.48, color="gray", ls=":", label="thesis RMS 3.48 cm (0-10 m)")
    tails = [np.percentile(np.abs(r.error_m[r.true_m <= 10.0]) * 100, 99.5) for r in rows_by_method.values()
             if np.any(r.true_m <= 10.0)]
    if tails:
        ax.set_xlim(0, max(max(tails), 4.0))  # the last half per cent (a few metres of scale outliers) off the plot
    ax.set(xlabel="|distance error|, cm (0-10 m)", ylabel="share of rows", title="car-to-corner distance errors")
    written.append(_finish(fig, ax, Path(f"{stem}_cdf.png")))

    rows = rows_by_method.get("smoother")
    if rows is not None and np.any(np.isfinite(rows.std_m)):
        ok = np.isfinite(rows.std_m) & (rows.std_m > 0) & (rows.true_m <= 10.0)
        z = np.sort(np.abs(rows.error_m[ok] / rows.std_m[ok]))
        from scipy.stats import norm

        k = np.linspace(0, 4, 200)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(k, np.searchsorted(z, k) / max(len(z), 1), label="smoother")
        ax.plot(k, 2 * norm.cdf(k) - 1, "k--", label="Gaussian (honest)")
        ax.axhspan(0.60, 0.76, xmin=0.22, xmax=0.28, color="green", alpha=0.2, label="1-sigma target 60-76 %")
        ax.set(xlabel="k (|error| / stated sigma)", ylabel="share of rows within k sigma", title="uncertainty calibration")
        written.append(_finish(fig, ax, Path(f"{stem}_calibration.png")))

    fig, ax = plt.subplots(figsize=(6, 4))
    bins = np.arange(0, 10.01, 0.5)
    for method, rows in rows_by_method.items():
        idx = np.digitize(rows.true_m, bins) - 1
        centres, means, rms = [], [], []
        for i in range(len(bins) - 1):
            e = rows.error_m[idx == i]
            if len(e) >= 5:
                centres.append(0.5 * (bins[i] + bins[i + 1]))
                means.append(100 * np.mean(e))
                rms.append(100 * np.sqrt(np.mean(e ** 2)))
        ax.plot(centres, means, marker="o", label=f"{method} mean")
        ax.plot(centres, rms, ls="--", label=f"{method} RMS")
    ax.set(xlabel="true distance, m", ylabel="error, cm", title="distance error against distance")
    written.append(_finish(fig, ax, Path(f"{stem}_profile.png")))
    return written


# ---------------------------------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="one tiny flight (960 px, 10 frames at 5 fps): for tests")
    parser.add_argument("--resume", action="store_true", help="reuse the finished steps of an earlier run")
    parser.add_argument("--out", type=Path, default=None,
                        help="the JSON (default results/compare_parking.json; --quick: in --scratch)")
    parser.add_argument("--scratch", type=Path, default=ROOT / "results" / "_scratch" / "compare_parking",
                        help="flights and park outputs (default results/_scratch/compare_parking, git-ignored)")
    parser.add_argument("--width", type=int, default=None, help="video width, px (default 960)")
    parser.add_argument("--fps", type=float, default=None, help="frame rate (default 5; --quick 5)")
    parser.add_argument("--frames", type=int, default=None, help="frames per flight (default: the whole manoeuvre; "
                                                                 "--quick 10)")
    parser.add_argument("--cases", nargs="*", help="only the cases of these names (e.g. hover_20m_s1)")
    parser.add_argument("--kinds", action="store_true",
                        help="the lots and flights of issue 17 as well (entrance lines, double lines, angled rows, a "
                             "drone turning with a reversing car)")
    return parser.parse_args(argv)


def _took(step: dict) -> str:
    return "reused" if step.get("reused") else f"{step['wall_s']} s"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.quick:
        settings = Settings(args.width or 960, args.fps or 5.0, args.frames or 10)
        cases = QUICK_CASES
        scratch = args.scratch / "quick" if args.scratch == parse_args([]).scratch else args.scratch
        out_json = args.out or scratch / "compare_parking.json"
    else:
        settings = Settings(args.width or 960, args.fps or 5.0, args.frames)
        cases = FULL_CASES + (KIND_CASES if args.kinds else ())
        scratch = args.scratch
        out_json = args.out or ROOT / "results" / "compare_parking.json"
    if args.cases:
        cases = tuple(c for c in cases if c.name in set(args.cases))
    started = time.perf_counter()
    per_case, runs = {}, {m: [] for m in METHODS}
    failures = []
    for case in cases:
        flight = scratch / "flights" / case.name
        sim = run_step(settings.simulate_argv(case, flight), flight, scratch / "logs" / f"{case.name}.simulate.log",
                       args.resume)
        print(f"{case.name}: simulate {_took(sim)}", file=sys.stderr)
        if sim["returncode"] != 0:
            failures.append({"case": case.name, "step": "simulate", "message": sim.get("message")})
            continue
        record = {"mode": case.mode, "altitude_m": case.altitude_m, "seed": case.seed, "lot": case.lot,
                  "reverse": case.reverse, "simulate": sim, "methods": {}}
        for method in METHODS:
            out = scratch / "park" / f"{case.name}_{method}"
            step = run_step(park_argv(flight, out, method), out, scratch / "logs" / f"{case.name}.{method}.log",
                            args.resume)
            print(f"{case.name}: park {method} {_took(step)}",
                  file=sys.stderr)
            if step["returncode"] != 0:
                failures.append({"case": case.name, "step": method, "message": step.get("message")})
                continue
            rows, rec = judge_run(out, flight / "truth")
            summary = json.loads((out / "summary.json").read_text())
            rec["estimates_from"] = summary.get("estimates_from")
            rec["step"] = step
            record["methods"][method] = rec
            runs[method].append((rows, rec, case.mode, case.lot))
        per_case[case.name] = record

    pooled = {m: pool([(r, rec) for r, rec, _, _ in runs[m]]) for m in METHODS}
    by_mode = {mode: {m: pool([(r, rec) for r, rec, md, _ in runs[m] if md == mode]) for m in METHODS}
               for mode in sorted({c.mode for c in cases})}
    by_lot = {lot: {m: pool([(r, rec) for r, rec, _, kind in runs[m] if kind == lot]) for m in METHODS}
              for lot in sorted({c.lot for c in cases})}
    targets = issue_targets(pooled) if all(runs[m] for m in METHODS) else {}
    written = plots({m: Rows.concat([r for r, _, _, _ in runs[m]]) for m in METHODS if runs[m]}, out_json) \
        if any(runs.values()) else []
    result = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty_files": [line[3:] for line in _git("status", "--porcelain", "--", "frontend", "estimation",
                                                        "datasets", "skygraph").splitlines()],
        "settings": {"quick": args.quick, "width_px": settings.width_px, "fps": settings.fps,
                     "frames": settings.frames or "whole manoeuvre", "standstill_below_mps": STANDSTILL_MPS,
                     "cases": [c.name for c in cases],
                     "note": "reduced resolution and frame rate: the roof marker is 18 px a side at 960 px (72 at "
                             "the thesis's 4K); distances binned by true distance as the thesis's Table 3.1"},
        "thesis_table_3_1_0_10m": {"mae_cm": _cm(THESIS_TABLE_3_1["mae_m"]),
                                   "mae_plus_1sigma_cm": _cm(THESIS_TABLE_3_1["mae_plus_1sigma_m"]),
                                   "rms_cm": _cm(THESIS_TABLE_3_1["rms_m"]), "are_pct": THESIS_TABLE_3_1["are_pct"]},
        "pooled": pooled,
        "by_mode": by_mode,
        "by_lot": by_lot,
        "cases": per_case,
        "targets": targets,
        "case_targets": case_targets(per_case),
        "kind_targets": kind_targets(per_case, by_lot, by_mode),
        "failures": failures,
        "plots": written,
        "wall_s": round(time.perf_counter() - started, 1),
    }
    out_json.parent.mkdir(parents=True, exist_ok=True)
    write_json(out_json, result)
    for name, t in targets.items():
        print(f"{name}: {'met' if t['met'] else 'NOT met'} {t}", file=sys.stderr)
    for name, t in {**result["kind_targets"]["kinds_judged"], **result["case_targets"]["cases"]}.items():
        missed = [k for k, ok in t["checks"].items() if not ok]
        print(f"{name}: {'every target met' if t['met'] else 'NOT met: ' + ', '.join(missed)}", file=sys.stderr)
    print(f"wrote {out_json}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
