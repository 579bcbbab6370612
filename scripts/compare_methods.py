"""Every tracking method side by side on the same simulated paving flights.

    .venv/bin/python scripts/compare_methods.py                 # the full experiment (about an hour on 2 cores)
    .venv/bin/python scripts/compare_methods.py --quick         # one tiny flight, two methods (tests)
    .venv/bin/python scripts/compare_methods.py --resume        # reuse finished steps: rebuild JSON and plots

For each case (altitude x hover/follow, a fixed seed each) the flight is
simulated once under realistic conditions (survey 1-sigma 5 cm, `--noise mild`,
`--calibration-error mild`, 1920 px, 250 frames) into a scratch directory, then
tracked by every method on that same video, each run through the real CLI
(`skygraph simulate`, `skygraph track`) in its own process so wall and CPU
times are the method's own:

- pnp_paper: per-frame PnP, target on the z = 0 plane (the paving paper);
- pnp: per-frame PnP, target at its marker height (height-correct);
- filter, filter_rts: the Kalman filter on the PnP positions, without and with
  the RTS backward pass;
- smoother: the batch factor graph;
- smoother_online: the online smoother, when `skygraph track` has `--online`.

Each is evaluated as `skygraph evaluate` does (skygraph.evaluate), and the
per-frame errors are pooled over altitudes per mode. Coverage counts only the
frames the truth marks as in view (truth/<target>.csv `visible`). `track` runs
with `--no-report --log-image-rate 0`: the report and logged JPEGs are not the
method, and would only add the same cost to every run.

The smoother's feature-marker positions are compared with the truth
(truth/site_true.yaml) beside the survey's (site.yaml) when the smoother's
output directory has a features.csv (`marker_id,x,y,z`, as skygraph.report.track_data
reads it); the survey's errors are reported either way.

Writes --out (results/compare_methods.json): settings, per case and method the
metrics, pooled metrics per mode, and the issue's targets as booleans with the
numbers they were judged on; and PNGs beside it (results/compare_methods_*.png):
error CDFs with the 50/75/95 % levels (pooled per mode, and per altitude),
update rate per method, and uncertainty calibration against the ideal Gaussian.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from skygraph.estimation.metrics import P_1SIGMA, P_2SIGMA, calibration, error_stats, join_by_frame  # noqa: E402
from skygraph.config import load_site  # noqa: E402
from skygraph.evaluate import VISIBILITY_COLUMNS, evaluate_dirs  # noqa: E402
from skygraph.outputs import read_csv, read_target_csv, write_json  # noqa: E402

MODES = ("hover", "follow")
DEFAULT_ALTITUDES_M = (13.0, 18.0, 22.0, 27.0)
STEP_RECORD = "compare_step.json"
FEATURES_FILE = "features.csv"


@dataclass(frozen=True)
class Method:
    name: str
    track_args: tuple[str, ...]
    what: str


METHODS = (
    Method("pnp_paper", ("--method", "pnp", "--plane-z0"), "per-frame PnP, target on the z = 0 plane (paving paper)"),
    Method("pnp", ("--method", "pnp"), "per-frame PnP, target at its marker height"),
    Method("filter", ("--method", "filter"), "Kalman filter on the PnP positions"),
    Method("filter_rts", ("--method", "filter", "--rts"), "Kalman filter + RTS backward pass"),
    Method("smoother", ("--method", "smoother"), "batch factor-graph smoother"),
)
ONLINE = Method("smoother_online", ("--method", "smoother", "--online"), "online (fixed-lag) smoother")
COLOURS = {"pnp_paper": "tab:gray", "pnp": "tab:blue", "filter": "tab:orange", "filter_rts": "tab:red",
           "smoother": "tab:green", "smoother_online": "tab:purple"}

# The issue's targets.
SMOOTHER_P95_SHARE_OF_PNP = 0.5
CONTAINMENT_1SIGMA = (0.60, 0.76)
CONTAINMENT_2SIGMA_MIN = 0.90
ONLINE_P95_FACTOR = 1.5


@dataclass(frozen=True)
class Settings:
    """What every case shares."""

    frames: int = 250
    width_px: int = 1920
    noise: str = "mild"
    calibration_error: str = "mild"
    survey_sigma_m: float = 0.05


@dataclass(frozen=True)
class Case:
    mode: str
    """hover or follow."""
    altitude_m: float
    seed: int

    @property
    def name(self) -> str:
        return f"{self.mode}_{self.altitude_m:g}m"

    def simulate_argv(self, out: Path, settings: Settings) -> list[str]:
        argv = ["simulate", "paving", "--out", str(out), "--seed", str(self.seed), "--frames", str(settings.frames),
                "--width", str(settings.width_px), "--altitude", f"{self.altitude_m:g}", "--noise", settings.noise,
                "--calibration-error", settings.calibration_error, "--survey-sigma", f"{settings.survey_sigma_m:g}"]
        return argv + (["--follow"] if self.mode == "follow" else [])


def case_seed(base_seed: int, mode: str, altitude_m: float) -> int:
    """A case's seed from its own parameters, so adding or dropping altitudes leaves the others' flights alone."""
    return base_seed + 10 * int(round(altitude_m)) + MODES.index(mode)


def track_argv(flight: Path, out: Path, method: Method, params: Path | None = None) -> list[str]:
    """`skygraph track` of one method; `params`: a detector.yaml for every method alike."""
    extra = [] if params is None else ["--params", str(params)]
    return ["track", str(flight / "video.mp4"), "--camera", str(flight / "camera.yaml"), "--site",
            str(flight / "site.yaml"), *method.track_args, *extra, "--no-report", "--log-image-rate", "0",
            "--out", str(out)]


def track_dir_name(method: Method, params: Path | None) -> str:
    """Runs with a detector file sit beside the default ones, on the same flights."""
    return method.name if params is None else f"{method.name}@{params.stem}"


# ---------------------------------------------------------------------------
# running the CLI


@dataclass(frozen=True)
class Step:
    argv: tuple[str, ...]
    returncode: int
    wall_s: float
    cpu_s: float
    """User + system CPU of the process and its children."""
    message: str = ""
    """The last stderr line when it failed."""
    code: str = ""
    """code_state() when the step started."""

    def to_dict(self) -> dict:
        return {"argv": list(self.argv), "returncode": self.returncode, "wall_s": round(self.wall_s, 3),
                "cpu_s": round(self.cpu_s, 3), **({"code": self.code} if self.code else {}),
                **({"message": self.message} if self.message else {})}


CODE_DIRS = ("frontend", "estimation", "datasets", "skygraph")


def code_state() -> str:
    """HEAD's commit, plus a hash of uncommitted changes to the packages when there are any:
    the working tree is shared with engineers editing it, so a run's code is not always a commit."""
    import hashlib

    head = _git("rev-parse", "--short=12", "HEAD")
    digest = hashlib.sha1(_git("diff", "HEAD", "--", *CODE_DIRS).encode())
    untracked = _git("ls-files", "--others", "--exclude-standard", "--", *CODE_DIRS).split()
    for name in sorted(untracked):
        if name.endswith(".py"):
            digest.update(name.encode() + (ROOT / name).read_bytes())
    dirty = bool(_git("status", "--porcelain", "--", *CODE_DIRS))
    return f"{head}+{digest.hexdigest()[:10]}" if dirty else head


def run_skygraph(argv: list[str], log_path: Path) -> Step:
    """`skygraph ARGV` in a child process, output to `log_path`; its wall and CPU time."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    code = code_state()
    started = time.perf_counter()
    with log_path.open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "skygraph", *argv], stdout=log, stderr=subprocess.STDOUT,
                                cwd=ROOT)
        try:
            # wait4 rather than wait: the rusage of this child alone, even with --jobs 2.
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            proc.terminate()
            proc.wait()
            raise
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - started
    message = ""
    if proc.returncode != 0:
        lines = log_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
        message = lines[-1] if lines else f"exit status {proc.returncode}"
    return Step(tuple(argv), proc.returncode, wall, usage.ru_utime + usage.ru_stime, message, code)


def _reusable(directory: Path, argv: list[str]) -> Step | None:
    """The recorded step that made `directory`, when it ran these arguments and succeeded."""
    import json

    record = directory / STEP_RECORD
    if not record.is_file():
        return None
    data = json.loads(record.read_text())
    if data.get("argv") != argv or data.get("returncode") != 0:
        return None
    return Step(tuple(argv), 0, float(data["wall_s"]), float(data["cpu_s"]), code=data.get("code", ""))


def run_step(argv: list[str], out: Path, log_path: Path, resume: bool) -> tuple[Step, bool]:
    """Run (or with `resume`, reuse) the step that writes directory `out`; (step, reused)."""
    if resume and (step := _reusable(out, argv)) is not None:
        return step, True
    if out.exists():
        shutil.rmtree(out)  # stale files of an older run (e.g. a features.csv) must not be read as this one's
    step = run_skygraph(argv, log_path)
    if step.returncode == 0:
        write_json(out / STEP_RECORD, step.to_dict())
    return step, False


# ---------------------------------------------------------------------------
# reading one run back


@dataclass(frozen=True)
class TargetRun:
    """One target's per-frame errors for one method on one flight."""

    error_xyz_m: np.ndarray
    """Nx3 estimate minus truth, frames with both."""
    std_xyz_m: np.ndarray
    """Nx3 stated 1-sigma (NaN where none)."""
    n_in_view: int
    n_covered: int
    """In-view truth frames with an estimate."""
    frames: np.ndarray | None = None
    """Video frame of each error row."""

    @property
    def horizontal_m(self) -> np.ndarray:
        return np.hypot(self.error_xyz_m[:, 0], self.error_xyz_m[:, 1])

    def on_frames(self, frames: np.ndarray) -> np.ndarray:
        """Horizontal errors of the frames among `frames` (all when this run has no frame list)."""
        if self.frames is None:
            return self.horizontal_m
        return self.horizontal_m[np.isin(self.frames, frames)]


def _visible(table) -> np.ndarray:
    for column in VISIBILITY_COLUMNS:
        if column in table.columns:
            return table[column].astype(bool)
    return np.ones(len(table), dtype=bool)


def read_target_run(estimate_csv: Path, truth_csv: Path) -> TargetRun:
    est, truth = read_target_csv(estimate_csv), read_target_csv(truth_csv)
    est_idx, truth_idx = join_by_frame(est["frame"], truth["frame"])
    est_xyz = np.column_stack([est["x"], est["y"], est["z"]])
    truth_xyz = np.column_stack([truth["x"], truth["y"], truth["z"]])
    if all(c in est.columns for c in ("std_x", "std_y", "std_z")):
        std = np.column_stack([est["std_x"], est["std_y"], est["std_z"]])[est_idx]
    else:
        std = np.full((len(est_idx), 3), np.nan)
    visible = _visible(truth)
    return TargetRun(est_xyz[est_idx] - truth_xyz[truth_idx], std, int(visible.sum()), int(visible[truth_idx].sum()),
                     truth["frame"][truth_idx].astype(np.int64))


def _cm(value) -> float | None:
    return None if value is None or not math.isfinite(value) else round(100 * float(value), 3)


def _share(value) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), 4)


def accuracy_record(runs: list[TargetRun]) -> dict:
    """Horizontal error statistics (cm), coverage and calibration of one or more runs pooled."""
    horizontal = np.concatenate([r.horizontal_m for r in runs]) if runs else np.zeros(0)
    stats = error_stats(horizontal)
    n_in_view = sum(r.n_in_view for r in runs)
    n_covered = sum(r.n_covered for r in runs)
    errors = np.concatenate([r.error_xyz_m for r in runs]) if runs else np.zeros((0, 3))
    std = np.concatenate([r.std_xyz_m for r in runs]) if runs else np.zeros((0, 3))
    calib = calibration(errors, std)
    return {
        "horizontal_cm": {"p50": _cm(stats.p50), "p75": _cm(stats.p75), "p95": _cm(stats.p95),
                          "rms": _cm(stats.rms), "max": _cm(stats.max)},
        "n_estimated": stats.n,
        "n_in_view": n_in_view,
        "n_covered": n_covered,
        "coverage": _share(n_covered / n_in_view) if n_in_view else None,
        "calibration": None if calib.n == 0 else {
            "n": calib.n,
            "axis_1sigma": _share(calib.axis_within_1sigma), "axis_2sigma": _share(calib.axis_within_2sigma),
            "horizontal_1sigma": _share(calib.horizontal_within_1sigma),
            "horizontal_2sigma": _share(calib.horizontal_within_2sigma),
        },
    }


def _summary(directory: Path) -> dict:
    import json

    path = directory / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def method_record(estimate_dir: Path, flight: Path, step: Step, target_runs: dict[str, TargetRun]) -> dict:
    """Everything the comparison keeps of one method on one flight."""
    summary = _summary(estimate_dir)
    evaluation = evaluate_dirs(estimate_dir, flight)  # what `skygraph evaluate` prints, kept as metrics.json
    write_json(estimate_dir / "metrics.json", evaluation.to_dict())
    timings = summary.get("timings", {})
    targets = {}
    for name, run in target_runs.items():
        targets[name] = {**accuracy_record([run]),
                         "update_rate_hz": summary.get("update_rate_hz", {}).get(name)}
    camera = evaluation.camera
    solver = summary.get("solver", {})
    return {
        "estimates_from": summary.get("estimates_from"),
        **({"fallback": summary["fallback"]} if summary.get("fallback") else {}),
        **({"solver_status": solver.get("status"), "solver_iterations": solver.get("iterations")}
           if "status" in solver else {}),
        **({"online_latency_ms": solver["online_latency_ms"]} if "online_latency_ms" in solver else {}),
        "targets": targets,
        "camera_position_cm": None if camera is None else {
            "p50": _cm(camera.position_3d.p50), "p95": _cm(camera.position_3d.p95)},
        "code": step.code or None,
        "time_s": {
            "process_wall": round(step.wall_s, 2), "process_cpu": round(step.cpu_s, 2),
            **{f"{stage}_wall": round(t["wall_s"], 2) for stage, t in timings.items()},
            **{f"{stage}_cpu": round(t["cpu_s"], 2) for stage, t in timings.items()},
        },
    }


def feature_marker_record(flight: Path, smoother_dir: Path | None) -> dict:
    """Per feature marker: the survey's error (site.yaml against truth/site_true.yaml) and, when
    the smoother wrote features.csv, its estimate's error; cm, horizontal and 3-D."""
    truth = {m.marker_id: m.site_t_marker for m in load_site(flight / "truth" / "site_true.yaml").feature_markers}
    survey = {m.marker_id: m.site_t_marker for m in load_site(flight / "site.yaml").feature_markers}
    estimated: dict[int, np.ndarray] = {}
    features_csv = None if smoother_dir is None else smoother_dir / FEATURES_FILE
    if features_csv is not None and features_csv.is_file():
        table = read_csv(features_csv, ("marker_id", "x", "y", "z"))
        for row, marker_id in enumerate(table["marker_id"].astype(int)):
            estimated[int(marker_id)] = np.array([table["x"][row], table["y"][row], table["z"][row]])

    def errors(position: np.ndarray, true: np.ndarray) -> dict:
        delta = position - true
        return {"horizontal_cm": _cm(math.hypot(delta[0], delta[1])), "3d_cm": _cm(float(np.linalg.norm(delta)))}

    markers = []
    for marker_id, true in sorted(truth.items()):
        entry = {"marker_id": marker_id}
        if marker_id in survey:
            entry["survey"] = errors(survey[marker_id], true)
        if marker_id in estimated:
            entry["smoother"] = errors(estimated[marker_id], true)
        markers.append(entry)

    def rms(source: str) -> float | None:
        values = [m[source]["horizontal_cm"] for m in markers if source in m]
        return round(float(np.sqrt(np.mean(np.square(values)))), 3) if values else None

    return {
        "smoother_source": str(features_csv) if estimated else None,
        "note": None if estimated else
        f"the smoother's output has no {FEATURES_FILE}: skygraph track does not write its feature-marker estimates",
        "survey_horizontal_rms_cm": rms("survey"),
        "smoother_horizontal_rms_cm": rms("smoother"),
        "markers": markers,
    }


# ---------------------------------------------------------------------------
# one case


@dataclass
class CaseResult:
    case: Case
    simulate: Step | None = None
    record: dict = field(default_factory=dict)
    runs: dict[str, dict[str, TargetRun]] = field(default_factory=dict)
    """method -> target name -> per-frame errors."""
    failures: list[str] = field(default_factory=list)


def run_case(case: Case, methods: tuple[Method, ...], settings: Settings, scratch: Path, reuse_flight: bool,
             reuse_tracks: bool, progress, params: Path | None = None) -> CaseResult:
    """Simulate the case's flight, track it with every method, read each run back; with
    `reuse_flight` / `reuse_tracks` steps whose recorded command lines match are not run again."""
    result = CaseResult(case)
    case_dir = scratch / case.name
    flight = case_dir / "flight"
    logs = scratch / "logs"
    step, reused = run_step(case.simulate_argv(flight, settings), flight, logs / f"{case.name}_simulate.log",
                            reuse_flight)
    progress(f"{case.name}: simulate {'reused' if reused else f'{step.wall_s:.0f} s'}")
    result.simulate = step
    result.record = {"name": case.name, "mode": case.mode, "altitude_m": case.altitude_m, "seed": case.seed,
                     "simulate": step.to_dict(), "simulate_reused": reused, "methods": {}}
    if step.returncode != 0:
        result.failures.append(f"{case.name} simulate: {step.message}")
        for _ in methods:
            progress(None)
        return result
    truth_files = {p.stem: p for p in sorted((flight / "truth").glob("*.csv")) if p.name != "camera.csv"}
    for method in methods:
        out = case_dir / track_dir_name(method, params)
        # A track run is only as current as its flight: a flight made again invalidates it.
        step, reused = run_step(track_argv(flight, out, method, params), out, logs / f"{case.name}_{out.name}.log",
                                reuse_tracks and result.record["simulate_reused"])
        progress(f"{case.name}: {method.name} {'reused' if reused else f'{step.wall_s:.0f} s'}")
        if step.returncode != 0:
            result.failures.append(f"{case.name} {method.name}: {step.message}")
            result.record["methods"][method.name] = {"error": step.message, "step": step.to_dict()}
            continue
        runs = {name: read_target_run(out / f"{name}.csv", path) for name, path in truth_files.items()
                if (out / f"{name}.csv").is_file()}
        result.runs[method.name] = runs
        result.record["methods"][method.name] = method_record(out, flight, step, runs)
    smoother = next(m for m in METHODS if m.name == "smoother")
    smoother_dir = case_dir / track_dir_name(smoother, params) if smoother.name in result.runs else None
    result.record["feature_markers"] = feature_marker_record(flight, smoother_dir)
    return result


# ---------------------------------------------------------------------------
# pooling and the issue's targets


def pooled_records(results: list[CaseResult], methods: tuple[Method, ...]) -> dict:
    """mode -> method -> accuracy pooled over that mode's cases and targets, with update rate and time."""
    pooled: dict[str, dict] = {}
    for mode in MODES:
        chosen = [r for r in results if r.case.mode == mode]
        if not chosen:
            continue
        pooled[mode] = {}
        for method in methods:
            runs = [run for r in chosen for run in r.runs.get(method.name, {}).values()]
            records = [r.record["methods"].get(method.name, {}) for r in chosen]
            records = [rec for rec in records if "targets" in rec]
            if not runs:
                pooled[mode][method.name] = None
                continue
            rates = [t["update_rate_hz"] for rec in records for t in rec["targets"].values()
                     if t["update_rate_hz"] is not None]
            # The same statistics on only the frames height-correct pnp estimated too: where
            # pnp has no answer the others work from less, so their all-frame numbers are not like for like.
            common = [run.on_frames(r.runs["pnp"][name].frames) for r in chosen
                      for name, run in r.runs.get(method.name, {}).items()
                      if name in r.runs.get("pnp", {}) and r.runs["pnp"][name].frames is not None]
            common_stats = error_stats(np.concatenate(common)) if common else None
            pooled[mode][method.name] = {
                **accuracy_record(runs),
                "cases": [r.case.name for r in chosen if method.name in r.runs],
                "update_rate_hz_mean": round(float(np.mean(rates)), 3) if rates else None,
                "process_wall_s_mean": round(float(np.mean([rec["time_s"]["process_wall"] for rec in records])), 2),
                "process_cpu_s_mean": round(float(np.mean([rec["time_s"]["process_cpu"] for rec in records])), 2),
                "fallbacks": sum(1 for rec in records if rec.get("fallback")),
                "horizontal_cm_on_pnp_frames": None if common_stats is None else {
                    "n": common_stats.n, "p50": _cm(common_stats.p50), "p95": _cm(common_stats.p95)},
            }
    return pooled


def _p95(pooled: dict, mode: str, method: str) -> float | None:
    record = pooled.get(mode, {}).get(method)
    return None if record is None else record["horizontal_cm"]["p95"]


def _judge(checks: dict[str, tuple[bool | None, dict]], rule: str) -> dict:
    """A target over modes: met when every mode's check is (None when no mode could be judged)."""
    verdicts = [ok for ok, _ in checks.values() if ok is not None]
    met = None if not verdicts or len(verdicts) < len(checks) else all(verdicts)
    return {"rule": rule, "met": met, **{mode: {"met": ok, **numbers} for mode, (ok, numbers) in checks.items()}}


def issue_targets(pooled: dict) -> dict:
    """The issue's targets, each judged per mode on the numbers pooled over altitudes."""
    modes = [m for m in MODES if m in pooled]
    targets = {}

    checks = {}
    for mode in modes:
        smoother, pnp = _p95(pooled, mode, "smoother"), _p95(pooled, mode, "pnp")
        ok = None if smoother is None or pnp is None else smoother <= SMOOTHER_P95_SHARE_OF_PNP * pnp
        common = (pooled[mode].get("smoother") or {}).get("horizontal_cm_on_pnp_frames") or {}
        checks[mode] = (ok, {"smoother_p95_cm": smoother, "pnp_p95_cm": pnp,
                             "ratio": None if ok is None else round(smoother / pnp, 3),
                             "smoother_p95_cm_on_pnp_frames": common.get("p95")})
    targets["smoother_p95_vs_pnp"] = _judge(
        checks, f"smoother p95 <= {SMOOTHER_P95_SHARE_OF_PNP} x height-correct pnp p95 (horizontal)")

    checks = {}
    for mode in modes:
        smoother, pnp = pooled[mode].get("smoother"), pooled[mode].get("pnp")
        ok = None if smoother is None else smoother["n_covered"] == smoother["n_in_view"]
        checks[mode] = (ok, {"smoother_coverage": None if smoother is None else smoother["coverage"],
                             "pnp_coverage": None if pnp is None else pnp["coverage"],
                             "in_view_frames": None if smoother is None else smoother["n_in_view"]})
    targets["smoother_full_coverage"] = _judge(checks, "smoother estimates 100 % of the in-view frames")

    for key, (lo, hi), rule in (
        ("smoother_1sigma_containment", CONTAINMENT_1SIGMA,
         f"smoother per-axis 1-sigma containment in [{CONTAINMENT_1SIGMA[0]:.0%}, {CONTAINMENT_1SIGMA[1]:.0%}]"),
        ("smoother_2sigma_containment", (CONTAINMENT_2SIGMA_MIN, 1.0),
         f"smoother per-axis 2-sigma containment >= {CONTAINMENT_2SIGMA_MIN:.0%}"),
    ):
        checks = {}
        for mode in modes:
            smoother = pooled[mode].get("smoother")
            calib = None if smoother is None else smoother["calibration"]
            field_name = "axis_1sigma" if "1sigma" in key else "axis_2sigma"
            value = None if calib is None else calib[field_name]
            checks[mode] = (None if value is None else lo <= value <= hi, {field_name: value})
        targets[key] = _judge(checks, rule)

    for name in ("filter", "filter_rts"):
        checks = {}
        for mode in modes:
            p95 = {m: _p95(pooled, mode, m) for m in ("smoother", name, "pnp")}
            ok = None if None in p95.values() else p95["smoother"] <= p95[name] <= p95["pnp"]
            checks[mode] = (ok, {f"{m}_p95_cm": v for m, v in p95.items()})
        targets[f"{name}_between_pnp_and_smoother"] = _judge(
            checks, f"smoother p95 <= {name} p95 <= height-correct pnp p95")

    checks = {}
    for mode in modes:
        online, smoother = _p95(pooled, mode, ONLINE.name), _p95(pooled, mode, "smoother")
        ok = None if online is None or smoother is None else online <= ONLINE_P95_FACTOR * smoother
        checks[mode] = (ok, {"online_p95_cm": online, "smoother_p95_cm": smoother})
    targets["online_within_1_5x_smoother"] = _judge(checks, f"online p95 <= {ONLINE_P95_FACTOR} x smoother p95")
    if all(checks[mode][1]["online_p95_cm"] is None for mode in modes):
        targets["online_within_1_5x_smoother"]["note"] = "not judged: skygraph track has no --online"
    return targets


# ---------------------------------------------------------------------------
# plots


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _cdf_axes(ax, runs_by_method: dict[str, list[TargetRun]], title: str) -> None:
    for level in (0.5, 0.75, 0.95):
        ax.axhline(level, color="0.6", lw=0.8, ls="--")
        ax.text(1.0, level, f" {level:.0%}", transform=ax.get_yaxis_transform(), va="center", fontsize=7, color="0.4")
    for name, runs in runs_by_method.items():
        errors_cm = np.sort(np.concatenate([r.horizontal_m for r in runs])) * 100 if runs else np.zeros(0)
        if errors_cm.size == 0:
            continue
        share = np.arange(1, errors_cm.size + 1) / errors_cm.size
        p95 = float(np.percentile(errors_cm, 95))
        ax.step(errors_cm, share, where="post", color=COLOURS.get(name),
                label=f"{name} (p95 {p95:.1f} cm, {errors_cm.size} frames)")
    ax.set_xscale("log")
    from matplotlib.ticker import FuncFormatter, LogLocator

    # Plain centimetres on the log axis, at 1-2-5 steps: "2" reads faster than "2 x 10^0".
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.set_ylim(0, 1.0)
    ax.set_xlabel("horizontal error (cm, log scale)")
    ax.set_ylabel("share of estimated frames")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=7, loc="upper left")


def _runs(results: list[CaseResult], method: str, mode: str, altitude_m: float | None = None) -> list[TargetRun]:
    return [run for r in results if r.case.mode == mode and (altitude_m is None or r.case.altitude_m == altitude_m)
            for run in r.runs.get(method, {}).values()]


def plot_cdfs(results: list[CaseResult], methods: tuple[Method, ...], path: Path) -> None:
    plt = _pyplot()
    modes = [m for m in MODES if any(r.case.mode == m for r in results)]
    fig, axes = plt.subplots(1, len(modes), figsize=(6 * len(modes), 4.5), squeeze=False)
    for ax, mode in zip(axes[0], modes):
        altitudes = sorted({r.case.altitude_m for r in results if r.case.mode == mode})
        _cdf_axes(ax, {m.name: _runs(results, m.name, mode) for m in methods},
                  f"{mode}: pooled over {', '.join(f'{a:g}' for a in altitudes)} m")
    fig.suptitle("Horizontal error of the target marker centre, every method on the same flights", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_cdfs_by_altitude(results: list[CaseResult], methods: tuple[Method, ...], path: Path) -> None:
    plt = _pyplot()
    modes = [m for m in MODES if any(r.case.mode == m for r in results)]
    altitudes = sorted({r.case.altitude_m for r in results})
    fig, axes = plt.subplots(len(modes), len(altitudes), figsize=(4.2 * len(altitudes), 3.6 * len(modes)),
                             squeeze=False)
    for row, mode in enumerate(modes):
        for col, altitude in enumerate(altitudes):
            _cdf_axes(axes[row][col], {m.name: _runs(results, m.name, mode, altitude) for m in methods},
                      f"{mode}, {altitude:g} m")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_update_rates(results: list[CaseResult], methods: tuple[Method, ...], path: Path) -> None:
    plt = _pyplot()
    modes = [m for m in MODES if any(r.case.mode == m for r in results)]
    fig, ax = plt.subplots(figsize=(1.4 * len(methods) + 2, 4))
    width = 0.8 / len(modes)
    for k, mode in enumerate(modes):
        for i, method in enumerate(methods):
            rates = [t["update_rate_hz"] for r in results if r.case.mode == mode
                     for t in r.record["methods"].get(method.name, {}).get("targets", {}).values()
                     if t["update_rate_hz"] is not None]
            if not rates:
                continue
            x = i + (k - (len(modes) - 1) / 2) * width
            ax.bar(x, np.mean(rates), width * 0.9, color=COLOURS.get(method.name), alpha=0.45 if k else 0.9,
                   hatch="//" if k else None, edgecolor="k", lw=0.5)
            ax.plot(np.full(len(rates), x), rates, "k.", ms=4)
            ax.text(x, np.mean(rates), f"{np.mean(rates):.1f}", ha="center", va="bottom", fontsize=6)
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(facecolor="0.5", alpha=0.45 if k else 0.9, hatch="//" if k else None, edgecolor="k",
                             label=mode) for k, mode in enumerate(modes)], fontsize=8, loc="lower left")
    fps = {r.record.get("frame_rate_hz") for r in results} - {None}
    for rate in fps:
        ax.axhline(rate, color="0.4", ls="--", lw=0.8)
        ax.text(len(methods) - 0.5, rate, f"{rate:g} fps", va="bottom", ha="right", fontsize=7)
    ax.set_xticks(range(len(methods)), [m.name for m in methods], rotation=20)
    ax.set_ylabel("update rate (Hz, Eq. 5 over all frames)")
    ax.set_title("Target update rate (bars: mean over altitudes, dots: each)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_calibration(results: list[CaseResult], methods: tuple[Method, ...], path: Path) -> None:
    """Share of per-axis normalised errors |e| / sigma within k, against the Gaussian's erf(k / sqrt 2)."""
    from scipy.special import erf

    plt = _pyplot()
    modes = [m for m in MODES if any(r.case.mode == m for r in results)]
    fig, axes = plt.subplots(1, len(modes), figsize=(5.5 * len(modes), 4.3), squeeze=False)
    k = np.linspace(0, 3.5, 200)
    for ax, mode in zip(axes[0], modes):
        ax.plot(k, erf(k / np.sqrt(2)), "k-", lw=2, alpha=0.35, label="ideal (Gaussian)")
        for level in (P_1SIGMA, P_2SIGMA):
            ax.axhline(level, color="0.6", lw=0.8, ls="--")
        for method in methods:
            runs = _runs(results, method.name, mode)
            if not runs:
                continue
            e = np.concatenate([r.error_xyz_m for r in runs])
            s = np.concatenate([r.std_xyz_m for r in runs])
            usable = np.all(np.isfinite(s) & (s > 0), axis=1)
            if not usable.any():
                continue
            z = np.sort((np.abs(e[usable]) / s[usable]).ravel())
            share = np.searchsorted(z, k, side="right") / z.size
            within = [float(np.mean(z <= 1)), float(np.mean(z <= 2))]
            ax.plot(k, share, color=COLOURS.get(method.name),
                    label=f"{method.name} (1σ {within[0]:.0%}, 2σ {within[1]:.0%})")
            ax.plot([1, 2], within, "o", color=COLOURS.get(method.name), ms=4)
        ax.axhspan(*CONTAINMENT_1SIGMA, xmin=0, xmax=1, color="tab:green", alpha=0.06)
        ax.set_xlim(0, 3.5)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("k (per-axis |error| / stated 1-sigma)")
        ax.set_ylabel("share of axis errors within k sigma")
        ax.set_title(f"{mode}: uncertainty calibration, pooled over altitudes", fontsize=10)
        ax.grid(True, alpha=0.25)
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------
# tables


def _f(value, digits: int = 2, scale: float = 1.0) -> str:
    return "-" if value is None else f"{scale * value:.{digits}f}"


def text_table(pooled: dict, methods: tuple[Method, ...]) -> str:
    lines = []
    header = ("method", "p50", "p75", "p95", "rms", "max", "p95@pnp", "cover%", "rate Hz", "1sig%", "2sig%",
              "wall s", "cpu s")
    for mode, by_method in pooled.items():
        cases = next((rec["cases"] for rec in by_method.values() if rec), [])
        lines.append(f"{mode} (horizontal error in cm, pooled over {', '.join(cases)})")
        rows = [header]
        for method in methods:
            rec = by_method.get(method.name)
            if rec is None:
                rows.append((method.name, *("-",) * (len(header) - 1)))
                continue
            h, c = rec["horizontal_cm"], rec["calibration"] or {}
            rows.append((method.name + ("*" if rec["fallbacks"] else ""), _f(h["p50"]), _f(h["p75"]), _f(h["p95"]),
                         _f(h["rms"]), _f(h["max"]), _f((rec["horizontal_cm_on_pnp_frames"] or {}).get("p95")),
                         _f(rec["coverage"], 1, 100), _f(rec["update_rate_hz_mean"], 1),
                         _f(c.get("axis_1sigma"), 1, 100), _f(c.get("axis_2sigma"), 1, 100),
                         _f(rec["process_wall_s_mean"], 0), _f(rec["process_cpu_s_mean"], 0)))
        widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
        lines += ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(r, widths)))
                  for r in rows]
        lines.append("")
    if any(rec and rec["fallbacks"] for by_method in pooled.values() for rec in by_method.values()):
        lines.append("* in some cases the method fell back to pnp (see the case's fallback in the JSON)")
    lines.append("p95@pnp: p95 over only the frames height-correct pnp estimated too; cover%: of the in-view frames; "
                 "1sig%/2sig%: per-axis containment (68.3/95.4 ideal)")
    lines.append("wall s / cpu s: one skygraph track process (detection included), mean over cases")
    return "\n".join(lines)


def case_table(results: list[CaseResult], methods: tuple[Method, ...]) -> str:
    rows = [("case", *(m.name for m in methods), "survey rms")]
    for r in results:
        cells = []
        for method in methods:
            record = r.record["methods"].get(method.name, {})
            p95 = [t["horizontal_cm"]["p95"] for t in record.get("targets", {}).values()]
            cell = "/".join(_f(v, 1) for v in p95) if p95 else ("failed" if "error" in record else "-")
            cells.append(cell + ("*" if record.get("fallback") else ""))
        survey = r.record.get("feature_markers", {}).get("survey_horizontal_rms_cm")
        rows.append((r.case.name, *cells, _f(survey, 1)))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["p95 horizontal error per case (cm; * fell back to pnp); survey rms: the feature markers' "
             "horizontal survey error (cm)"]
    lines += ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
              for row in rows]
    return "\n".join(lines)


def targets_text(targets: dict) -> str:
    word = {True: "MET", False: "NOT MET", None: "n/a"}
    lines = ["the issue's targets (pooled over altitudes per mode):"]
    for name, t in targets.items():
        per_mode = "; ".join(f"{mode}: " + ", ".join(f"{k}={v}" for k, v in t[mode].items() if k != "met")
                             for mode in MODES if mode in t)
        lines.append(f"  {word[t['met']]:<8} {t['rule']}  [{per_mode}]" + (f"  ({t['note']})" if t.get("note") else ""))
    return "\n".join(lines)


def markdown_table(pooled: dict, methods: tuple[Method, ...]) -> str:
    modes = list(pooled)
    head = "| method | " + " | ".join(f"{m} p50 (cm) | {m} p95 (cm) | {m} coverage | {m} 1σ" for m in modes) + " |"
    rule = "|---|" + "---:|" * (4 * len(modes))
    rows = [head, rule]
    for method in methods:
        cells = []
        for mode in modes:
            rec = pooled[mode].get(method.name)
            if rec is None:
                cells += ["-"] * 4
                continue
            c = rec["calibration"] or {}
            cells += [_f(rec["horizontal_cm"]["p50"], 1), _f(rec["horizontal_cm"]["p95"], 1),
                      f"{_f(rec['coverage'], 1, 100)} %", "-" if not c else f"{_f(c['axis_1sigma'], 0, 100)} %"]
        rows.append(f"| {method.name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


# ---------------------------------------------------------------------------
# main


def online_available() -> bool:
    """Whether `skygraph track` takes --online (the online smoother)."""
    help_text = subprocess.run([sys.executable, "-m", "skygraph", "track", "--help"], capture_output=True,
                               text=True, cwd=ROOT, check=False).stdout
    return "--online" in help_text


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT, check=False).stdout.strip()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--altitudes", type=float, nargs="+", metavar="M",
                        help=f"drone altitudes, metres (default {' '.join(f'{a:g}' for a in DEFAULT_ALTITUDES_M)})")
    parser.add_argument("--modes", nargs="+", choices=MODES, help="hover and/or follow (default both)")
    parser.add_argument("--methods", nargs="+", metavar="NAME",
                        help=f"subset of {', '.join(m.name for m in (*METHODS, ONLINE))} (default all available)")
    parser.add_argument("--frames", type=int, help="frames per flight (default 250)")
    parser.add_argument("--width", type=int, help="image width, px (default 1920)")
    parser.add_argument("--noise", default="mild", help="skygraph simulate --noise (default mild)")
    parser.add_argument("--calibration-error", default="mild", help="skygraph simulate --calibration-error (default mild)")
    parser.add_argument("--survey-sigma", type=float, default=0.05, metavar="M", help="survey 1-sigma, m (default 0.05)")
    parser.add_argument("--seed", type=int, default=1000,
                        help="base seed; a case's seed is base + 10 x altitude + (0 hover, 1 follow)")
    parser.add_argument("--scratch", type=Path, default=ROOT / "results" / "_scratch" / "compare_methods",
                        help="where flights and track outputs go (default results/_scratch/compare_methods, git-ignored)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "compare_methods.json",
                        help="the JSON result; the PNGs go beside it as <stem>_*.png")
    parser.add_argument("--params", type=Path, metavar="detector.yaml",
                        help="skygraph track --params for every method (e.g. cornerRefinementMethod: edges); "
                             "its runs go beside the default ones, on the same flights")
    parser.add_argument("--jobs", type=int, default=1, choices=(1, 2), help="cases run at once (default 1)")
    parser.add_argument("--resume", action="store_true",
                        help="reuse every step whose recorded command line matches (blind to code changes)")
    parser.add_argument("--reuse-flights", action="store_true",
                        help="reuse matching simulated flights only (track again, e.g. after a frontend change)")
    parser.add_argument("--quick", action="store_true",
                        help="one tiny flight (hover, 13 m, 640 px, 15 frames) with pnp and smoother")
    args = parser.parse_args(argv)
    if args.quick:
        args.altitudes = args.altitudes or [13.0]
        args.modes = args.modes or ["hover"]
        args.methods = args.methods or ["pnp", "smoother"]
        args.frames = args.frames or 15
        args.width = args.width or 640
    args.altitudes = args.altitudes or list(DEFAULT_ALTITUDES_M)
    args.modes = args.modes or list(MODES)
    args.frames = args.frames or 250
    args.width = args.width or 1920
    if args.params is not None:
        if not args.params.is_file():
            parser.error(f"--params: no such file {args.params}")
        args.params = args.params.resolve()  # the track processes run from the repository root
    if args.frames < 2:
        parser.error(f"--frames: expected at least 2, got {args.frames}")
    if any(not a > 0 for a in args.altitudes):
        parser.error(f"--altitudes: expected positive metres, got {args.altitudes}")
    return args


def choose_methods(names: list[str] | None, online: bool) -> tuple[Method, ...]:
    available = METHODS + ((ONLINE,) if online else ())
    if names is None:
        return available
    by_name = {m.name: m for m in available}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        extra = " (skygraph track has no --online yet)" if ONLINE.name in unknown and not online else ""
        raise SystemExit(f"compare_methods: error: --methods: unknown or unavailable {', '.join(unknown)}{extra}; "
                         f"expected some of {', '.join(by_name)}")
    return tuple(m for m in available if m.name in names)


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    args = parse_args(argv)
    if argv is None:
        signal.signal(signal.SIGTERM, _interrupt)  # a killed run takes its running skygraph process with it
    started, started_utc = time.perf_counter(), datetime.now(timezone.utc)
    online = online_available()
    methods = choose_methods(args.methods, online)
    settings = Settings(args.frames, args.width, args.noise, args.calibration_error, args.survey_sigma)
    cases = [Case(mode, altitude, case_seed(args.seed, mode, altitude))
             for altitude in args.altitudes for mode in MODES if mode in args.modes]
    scratch: Path = args.scratch
    scratch.mkdir(parents=True, exist_ok=True)

    bar = tqdm(total=len(cases) * (1 + len(methods)), desc="compare", unit="step", disable=None, file=sys.stderr)

    def progress(text: str | None) -> None:
        bar.update(1)
        if text:
            tqdm.write(text, file=sys.stderr)

    def one(case: Case) -> CaseResult:
        return run_case(case, methods, settings, scratch, args.resume or args.reuse_flights, args.resume, progress,
                        args.params)

    with bar:
        if args.jobs == 1:
            results = [one(case) for case in cases]
        else:
            with ThreadPoolExecutor(args.jobs) as pool:
                results = list(pool.map(one, cases))

    for r in results:
        fps = _frame_rate(scratch / r.case.name / "flight")
        r.record["frame_rate_hz"] = fps
    pooled = pooled_records(results, methods)
    targets = issue_targets(pooled)
    out: Path = args.out
    plots = {
        "cdf": out.with_name(f"{out.stem}_cdf.png"),
        "cdf_by_altitude": out.with_name(f"{out.stem}_cdf_altitudes.png"),
        "update_rate": out.with_name(f"{out.stem}_update_rate.png"),
        "calibration": out.with_name(f"{out.stem}_calibration.png"),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_cdfs(results, methods, plots["cdf"])
    plot_cdfs_by_altitude(results, methods, plots["cdf_by_altitude"])
    plot_update_rates(results, methods, plots["update_rate"])
    plot_calibration(results, methods, plots["calibration"])
    failures = [f for r in results for f in r.failures]
    elapsed = time.perf_counter() - started
    write_json(out, {
        "description": "every skygraph track method on the same simulated paving flights (scripts/compare_methods.py)",
        "command": ["scripts/compare_methods.py", *(sys.argv[1:] if argv is None else argv)],
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty_files": [line[3:] for line in _git("status", "--porcelain").splitlines()],
        "code_states": _code_states(results),
        "started_utc": started_utc.isoformat(timespec="seconds"),
        "wall_s": round(elapsed, 1),
        "steps_wall_s": round(_steps_wall_s(results), 1),
        "cpu_count": os.cpu_count(),
        "settings": {"frames": settings.frames, "width_px": settings.width_px, "noise": settings.noise,
                     "calibration_error": settings.calibration_error, "survey_sigma_m": settings.survey_sigma_m,
                     "altitudes_m": args.altitudes, "modes": args.modes, "base_seed": args.seed,
                     "track_extra_args": ["--no-report", "--log-image-rate", "0"],
                     "detector_params": None if args.params is None else {
                         "file": str(args.params), "text": args.params.read_text(encoding="utf-8")}},
        "methods": {m.name: {"track_args": list(m.track_args), "what": m.what} for m in methods},
        "online_available": online,
        "targets": targets,
        **({"targets_over_survey_draws": draws} if (draws := survey_draw_targets(out)) else {}),
        "pooled": pooled,
        "cases": [r.record for r in results],
        "failures": failures,
        "plots": {k: p.name for k, p in plots.items()},
    })
    print(text_table(pooled, methods))
    print()
    print(case_table(results, methods))
    print()
    print(targets_text(targets))
    print()
    print(markdown_table(pooled, methods))
    print(f"\nwrote {out} and {', '.join(p.name for p in plots.values())} in {elapsed / 60:.1f} min "
          f"(the steps' processes: {_steps_wall_s(results) / 60:.1f} min)", file=sys.stderr)
    for failure in failures:
        print(f"compare_methods: failed: {failure}", file=sys.stderr)
    return 1 if failures else 0


def survey_draw_targets(out: Path) -> dict | None:
    """The targets as scripts/survey_draws.py judged them on many survey draws of these
    same flights (survey_draws.json beside `out`), when it has been run: one survey per
    flight, as here, leaves each mode's percentiles resting on four offsets."""
    import json

    path = out.with_name("survey_draws.json")
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return {"source": path.name, "git_commit": data.get("git_commit"),
            "realisations": {mode: b["realisations"] for mode, b in data["pooled"].items()},
            "targets": data["targets"]}


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _steps_wall_s(results: list[CaseResult]) -> float:
    """Wall time of every simulate and track process as first run (reused steps count their
    recorded time): what the experiment costs from scratch, unlike `wall_s` after --resume."""
    total = 0.0
    for r in results:
        total += r.record["simulate"]["wall_s"]
        for record in r.record["methods"].values():
            total += record.get("time_s", {}).get("process_wall") or record.get("step", {}).get("wall_s", 0.0)
    return total


def _code_states(results: list[CaseResult]) -> dict[str, list[str]]:
    """code_state() -> the track runs made with it (more than one key: the tree changed during the run)."""
    states: dict[str, list[str]] = {}
    for r in results:
        for name, record in r.record["methods"].items():
            code = record.get("code") or record.get("step", {}).get("code") or "unknown"
            states.setdefault(code, []).append(f"{r.case.name}/{name}")
    return states


def _frame_rate(flight: Path) -> float | None:
    import json

    path = flight / "truth" / "simulation.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text()).get("config", {}).get("fps")


if __name__ == "__main__":
    sys.exit(main())
