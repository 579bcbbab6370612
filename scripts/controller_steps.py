#!/usr/bin/env python3
"""Step responses of the parking thesis's decoupled PID follower, in simulation.

The thesis (Table 3.2) reports rise time, settling time, peak and percent
overshoot for an x step, a y step, a yaw step and a joint step. Here each step
is a marker offset at t = 0 (the drone starts displaced from a still marker)
and the follower brings the drone back over it:

- x: the marker 3 m to the drone's right (image x),
- y: the marker 3 m behind the drone (image y),
- yaw: the marker turned 90 deg counter-clockwise from the drone's heading,
- joint: all three at once.

Responses are measured in the marker's frame (the marker heads along site x,
so image x at the end is site -y and image y is site -x), as the distance
covered towards the marker: 0 at the step, the step size when on top of it.
Nominal runs are noise-free, their figures measured against the settled value
with a 2 % band. The disturbed runs add gusts, hover jitter, altitude wander and
measurement noise over several seeds; they are measured against the commanded
value with a 10 % band, as the 2 % band lies inside the jitter.

The thesis's own figures are not stored here: the JSON holds null for them
(see THESIS_NOTE), and docs/papers.md quotes them beside ours.

    .venv/bin/python scripts/controller_steps.py [--out results] [--quick]
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from skygraph.datasets.drone import (  # noqa: E402
    DisturbanceConfig,
    DroneState,
    MeasurementNoise,
    SimulationConfig,
    StepMetrics,
    follow_trajectory,
    step_response_metrics,
)
from skygraph.outputs import write_json  # noqa: E402

STEP_M = 3.0
STEP_DEG = 90.0
FRAME_RATE_HZ = 30.0

THESIS_NOTE = (
    "Table 3.2 of the parking thesis was not found: searches of the stored web pages, documentation "
    "and code corpora (English and Swedish queries on drone, parking spot, roof marker, DJI virtual "
    "sticks, PID step response) returned no copy of the thesis. Its figures are null here, not estimated."
)

# (name, initial drone pose in the marker frame [px, py, yaw_deg], response axes)
STEPS = {
    "x": ((0.0, STEP_M, 0.0), ("x",)),
    "y": ((STEP_M, 0.0, 0.0), ("y",)),
    "yaw": ((0.0, 0.0, -STEP_DEG), ("yaw",)),
    "joint": ((STEP_M, STEP_M, -STEP_DEG), ("x", "y", "yaw")),
}
UNITS = {"x": "m", "y": "m", "yaw": "deg"}
FIGURES = ("rise_time_s", "settling_time_s", "peak", "overshoot_pct")
DISTURBED_BAND = 0.10
"""Settling band of the disturbed runs, about the commanded value: the nominal
2 % band (6 cm on 3 m) lies inside the hover jitter (about 0.1 m rms)."""


def responses(poses: np.ndarray, start: tuple[float, float, float]) -> dict[str, np.ndarray]:
    """Distance covered towards the marker along each axis, from the poses of a run."""
    px0, py0, yaw0_deg = start
    return {
        # image x of the final heading is site -y; image y is site -x
        "x": (py0 - poses[:, 1]) * np.sign(py0) if py0 else -poses[:, 1],
        "y": (px0 - poses[:, 0]) * np.sign(px0) if px0 else -poses[:, 0],
        "yaw": np.degrees(poses[:, 2]) - yaw0_deg,
    }


def run_step(name: str, config: SimulationConfig, duration_s: float, rng=None):
    start, _ = STEPS[name]
    t = np.arange(0.0, duration_s, 1.0 / FRAME_RATE_HZ)
    marker = np.zeros((t.size, 3))  # still, at the origin, heading along site x
    initial = DroneState(0.0, start[0], start[1], math.radians(start[2]), config.follower.hold_height_m)
    result = follow_trajectory(marker, t, config, rng, initial=initial)
    return t, responses(result.poses, start), result


def figures(metrics: StepMetrics, step: float) -> dict:
    return {
        "rise_time_s": metrics.rise_time_s,
        "settling_time_s": metrics.settling_time_s,
        "peak": metrics.peak,
        "peak_time_s": metrics.peak_time_s,
        "overshoot_pct": metrics.overshoot_pct,
        "steady_state_error": step - metrics.final,
    }


def step_size(axis: str) -> float:
    return STEP_DEG if axis == "yaw" else STEP_M


def disturbed_summary(runs: list[StepMetrics], step: float) -> dict:
    def median(values):
        values = [v for v in values if v is not None]
        return float(np.median(values)) if values else None

    return {
        "runs": len(runs),
        "reference": "commanded value",
        "settling_band": DISTURBED_BAND,
        "runs_settled_in_band": sum(m.settling_time_s is not None for m in runs),
        "median_rise_time_s": median([m.rise_time_s for m in runs]),
        "median_settling_time_s": median([m.settling_time_s for m in runs]),
        "max_settling_time_s": max((m.settling_time_s for m in runs if m.settling_time_s is not None), default=None),
        "median_peak": median([m.peak for m in runs]),
        "median_overshoot_pct": median([m.overshoot_pct for m in runs]),
        "max_overshoot_pct": float(max(m.overshoot_pct for m in runs)),
    }


def plot(path: Path, nominal: dict, disturbed_example: dict, quick: bool) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    colours = {"x": "tab:blue", "y": "tab:orange", "yaw": "tab:green"}
    for ax, name in zip(axes.ravel(), STEPS):
        t, resp, metrics = nominal[name]
        _, resp_d = disturbed_example[name]
        joint = len(STEPS[name][1]) > 1
        for axis in STEPS[name][1]:
            scale = 100.0 / step_size(axis) if joint else 1.0
            ax.plot(t, resp_d[axis] * scale, color=colours[axis], alpha=0.35, lw=1)
            label = f"{axis}" + (f" (% of {step_size(axis):g} {UNITS[axis]})" if joint else "")
            ax.plot(t, resp[axis] * scale, color=colours[axis], lw=1.8, label=label)
            m = metrics[axis]
            if m.settling_time_s is not None:
                ax.axvline(m.settling_time_s, color=colours[axis], ls=":", lw=1)
        target = 100.0 if joint else step_size(STEPS[name][1][0])
        for level in (0.98, 1.02):
            ax.axhline(target * level, color="grey", lw=0.6, ls="--")
        for level in (0.1, 0.9):
            ax.axhline(target * level, color="grey", lw=0.4, ls=":")
        axis = STEPS[name][1][0]
        if joint:
            ax.set_ylabel("response, % of step")
            ax.legend(loc="lower right", fontsize=8)
            summary = ", ".join(f"{a}: tr {metrics[a].rise_time_s:.2f} s" for a in STEPS[name][1])
        else:
            ax.set_ylabel(f"{axis} towards the marker ({UNITS[axis]})")
            m = metrics[axis]
            settle = "n/a" if m.settling_time_s is None else f"{m.settling_time_s:.2f} s"
            summary = f"tr {m.rise_time_s:.2f} s, ts {settle}, OS {m.overshoot_pct:.1f} %"
        ax.set_title(f"{name} step: {summary}", fontsize=10)
        ax.set_xlabel("time from the step (s)")
        ax.grid(alpha=0.3)
    fig.suptitle(
        "Decoupled PID follower, simulated step responses (bold: nominal; faint: gusts, jitter, altitude wander, noise)"
        + (" [quick]" if quick else ""),
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=ROOT / "results", help="directory for controller_steps.json/.png")
    parser.add_argument("--quick", action="store_true", help="short runs, two disturbed seeds (for tests)")
    parser.add_argument("--seed", type=int, default=7, help="first seed of the disturbed runs")
    args = parser.parse_args(argv)

    duration_s = 15.0 if args.quick else 30.0
    seeds = 2 if args.quick else 20
    nominal_config = SimulationConfig()
    disturbed_config = replace(nominal_config, disturbance=DisturbanceConfig(), noise=MeasurementNoise())

    nominal, disturbed_example, tests = {}, {}, {}
    for name, (start, axes) in STEPS.items():
        t, resp, _ = run_step(name, nominal_config, duration_s)
        metrics = {axis: step_response_metrics(t, resp[axis]) for axis in axes}
        nominal[name] = (t, resp, metrics)
        runs = {axis: [] for axis in axes}
        for k in tqdm(range(seeds), desc=f"{name} step, disturbed", disable=None, file=sys.stderr):
            _, resp_d, _ = run_step(name, disturbed_config, duration_s, np.random.default_rng(args.seed + k))
            for axis in axes:
                runs[axis].append(
                    step_response_metrics(t, resp_d[axis], initial=0.0, final=step_size(axis), band=DISTURBED_BAND)
                )
            if k == 0:
                disturbed_example[name] = (t, resp_d)
        tests[name] = {
            axis: {
                "step": step_size(axis),
                "unit": UNITS[axis],
                "ours": figures(metrics[axis], step_size(axis)),
                "ours_disturbed": disturbed_summary(runs[axis], step_size(axis)),
                "thesis": {key: None for key in FIGURES},
            }
            for axis in axes
        }

    c = nominal_config
    report = {
        "description": (
            "Step responses of the decoupled PID marker follower (datasets/drone.py) in simulation: "
            "rise time 10-90 %, settling time into a 2 % band around the settled value, peak, percent "
            "overshoot; times from the step; responses in the marker frame as the distance covered "
            "towards the marker."
        ),
        "thesis_table_3_2": {"available": False, "note": THESIS_NOTE},
        "settling_band": 0.02,
        "duration_s": duration_s,
        "frame_rate_hz": FRAME_RATE_HZ,
        "disturbed_seeds": list(range(args.seed, args.seed + seeds)),
        "disturbed_settling_band": DISTURBED_BAND,
        "config": {
            "camera": asdict(c.camera),
            "follower": asdict(c.follower),
            "dynamics": asdict(c.dynamics),
            "control_rate_hz": c.control_rate_hz,
            "latency_s": c.latency_s,
            "marker_height_m": c.marker_height_m,
            "disturbance": asdict(DisturbanceConfig()),
            "noise": asdict(MeasurementNoise()),
        },
        "tests": tests,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "controller_steps.json", report)
    plot(args.out / "controller_steps.png", nominal, disturbed_example, args.quick)

    for name, axes in tests.items():
        for axis, entry in axes.items():
            o = entry["ours"]
            settle = "never" if o["settling_time_s"] is None else f"{o['settling_time_s']:.2f} s"
            print(
                f"{name:5s} {axis:3s}: rise {o['rise_time_s']:.2f} s, settling {settle}, "
                f"peak {o['peak']:.2f} {entry['unit']}, overshoot {o['overshoot_pct']:.1f} %"
            )
    print(f"wrote {args.out / 'controller_steps.json'} and {args.out / 'controller_steps.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
