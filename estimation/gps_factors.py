"""GPS fixes as factors: a target's rover on its marker pose, the drone's on the camera.

Target (an RTK rover on the machine): ``gtsam.GPSFactor(E(t, frame), site_t,
Diagonal(sigma))``, Huber, whose error is the pose's translation minus the fix,
when the antenna is at the marker centre; ``gtsam.GPSFactorArm(E, site_t,
lever_arm, ...)`` when it is not (error: the antenna, E * lever_arm with the
lever arm in the marker's frame, minus the fix). Both are GTSAM's own C++
factors: a rover gives 1-10 fixes a second, too many for Python callbacks. An
antenna 0.3 m from the marker on a machine that turns moves 0.3 m about the
marker as it turns; taken at the marker, its fixes would pull the marker that
far (tests/test_clock_offsets.py pins both). An RTK fix is centimetres and, its
base being the site's survey reference, unbiased; each fix is an independent
measurement (the contract's sigma per fix).

Drone (its receiver and barometer, e.g. a DJI SRT): metre-level, and not
white: a consumer receiver's error wanders over minutes, and the altitude it
reports is barometric with an unknown zero. Treated as independent fixes at
video rate, 300 fixes of 1.5 m would claim 9 cm; so each fix used (at most one
per `camera_gps_interval_s`) is

    site_t(fix) = t(X(frame)) + R(X(frame)) l + b_k + white noise (the fix's sigma)

(l the receiver's lever arm in the camera's axes, GpsFixes.lever_arm_m; zero
by default: a small drone's antenna is centimetres from its camera, well
below its metre-level fixes, but a larger one's is not)

with b_k = B(k) a bias that random-walks between fixes
(`camera_gps_bias_walk_m_sqrt_s`) under a prior of `camera_gps_bias_sigma_m`
(tens of metres in z: that is the barometer's offset, so the altitude acts
as a loose prior with a bias, precise about changes and not about its zero).
Where markers fix the camera, the bias is learnt; where they do not, the
camera is as good as the bias and the fix, metres, honestly. The factor is a
gtsam.CustomFactor (no built-in one adds a site-frame offset to a pose's
translation); at one fix per second its Python cost is a few microseconds
per second of video per iteration.

Drone with RTK (GpsFixes.absolute: a DJI RTK record, fixed or float): its
position is centimetres and absolute, its height ellipsoidal (no barometer),
and it does not wander like a consumer fix; what is not known to centimetres
is where its antenna sits. So each such fix used (at most one per
RTK_INTERVAL_S) is

    site_t(fix) = t(X(frame)) + R(X(frame)) (l + a) + white noise (the fix's sigma)

with a = B(n) one flight-wide correction of the lever arm l, in the camera's
axes, under a prior of GpsFixes.lever_arm_sigma_m per axis (a tight 0.1 mm
when the lever arm is known), n the index after the consumer fixes' biases.
No bias, no random walk: the survey's common offset is then held by a
measurement from outside the survey (the markers' priors and the RTK fixes
meet in the cameras). A lever arm shifts the fixes by R (l + a): while the
camera's attitude is steady (a hover) a is the same as a constant offset of
the camera, so its prior bounds what RTK can add; turns make it observable.
A file that switches (fixed to single to none) gives each record its own
kind: the fixed and float ones here, the single ones into the bias chain,
the none ones nowhere. The RTK fixes come first in `camera_fixes_used`'s
tuple, the consumer ones after (so the last fix's bias is the consumer chain's
last when there is one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import Collection, Mapping, Sequence

import gtsam
import numpy as np

from skygraph.estimation import keys, noise
from skygraph.estimation.types import GpsFixes, SmootherOptions

RTK_INTERVAL_S = 0.2
"""At most one absolute (RTK) drone fix per this interval is used: DJI's RTK modules
solve at 5 Hz, and the SRT's video-rate copies of one solution are not independent."""
KNOWN_LEVER_ARM_SIGMA_M = 1e-4
"""The antenna correction's prior 1-sigma when the lever arm is known (sigma 0)."""


@dataclass(frozen=True)
class CameraFix:
    """One drone fix the graph uses, with its bias index."""

    bias_index: int
    frame: int
    stamp_ns: int
    site_t: np.ndarray
    sigma_m: np.ndarray
    lever_arm_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """The receiver in the camera's axes, metres."""
    absolute: bool = False
    """An RTK fix (see the module docstring): bias_index is then the antenna correction's."""
    lever_arm_sigma_m: float = 0.0
    """The antenna correction's prior 1-sigma per axis (absolute fixes), metres."""


def _fix_noise(sigma_m: np.ndarray, z_known: bool, options: SmootherOptions) -> gtsam.noiseModel.Base:
    sigmas = np.array(sigma_m, dtype=float)
    if not z_known:
        sigmas[2] = noise.FREE_SIGMA
    base = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(options.gps_robust_k), base)


def _measured(site_t: np.ndarray) -> tuple[np.ndarray, bool]:
    z_known = bool(np.isfinite(site_t[2]))
    return np.array([site_t[0], site_t[1], site_t[2] if z_known else 0.0]), z_known


def target_gps_factors(target_index: int, fixes: GpsFixes, frames: Collection[int],
                       options: SmootherOptions) -> gtsam.NonlinearFactorGraph:
    """One GPSFactor per fix on a frame of the target's span (`frames`)."""
    graph = gtsam.NonlinearFactorGraph()
    span = set(frames)
    for frame, site_t, sigma in zip(fixes.frames, fixes.site_t, fixes.sigma_m):
        if int(frame) not in span:
            continue
        measured, z_known = _measured(site_t)
        key, model = keys.target_pose_key(target_index, int(frame)), _fix_noise(sigma, z_known, options)
        if fixes.has_lever_arm:
            graph.add(gtsam.GPSFactorArm(key, measured, np.array(fixes.lever_arm_m), model))
        else:
            graph.add(gtsam.GPSFactor(key, measured, model))
    return graph


def camera_fixes_used(fixes: GpsFixes, camera_frames: Collection[int], stamps_ns: Mapping[int, int],
                      interval_s: float) -> tuple[CameraFix, ...]:
    """The drone fixes on frames with a camera, thinned to one per `interval_s`
    (consumer fixes) or RTK_INTERVAL_S (absolute ones): the first of each interval,
    with half a frame's slack so that a 1 s interval of a 30 fps join keeps every
    30th frame. The absolute fixes first, all with the antenna correction's bias
    index (after the consumer ones'), then the consumer fixes, each its own."""
    cameras = set(camera_frames)
    kept: dict[bool, list[tuple[int, int, np.ndarray, np.ndarray]]] = {True: [], False: []}
    last_ns: dict[bool, int | None] = {True: None, False: None}
    for frame, site_t, sigma, absolute in zip(fixes.frames, fixes.site_t, fixes.sigma_m, fixes.absolute):
        frame, absolute = int(frame), bool(absolute)
        if frame not in cameras:
            continue
        stamp = int(stamps_ns[frame])
        spacing_s = RTK_INTERVAL_S if absolute else interval_s
        if last_ns[absolute] is not None and stamp - last_ns[absolute] < spacing_s * 1e9 * 0.98:
            continue
        kept[absolute].append((frame, stamp, np.array(site_t, float), np.array(sigma, float)))
        last_ns[absolute] = stamp
    lever = np.array(fixes.lever_arm_m, float)
    antenna = len(kept[False])
    rtk = [CameraFix(antenna, frame, stamp, site_t, sigma, lever, True, fixes.lever_arm_sigma_m)
           for frame, stamp, site_t, sigma in kept[True]]
    consumer = [CameraFix(i, frame, stamp, site_t, sigma, lever) for i, (frame, stamp, site_t, sigma)
                in enumerate(kept[False])]
    return tuple(rtk + consumer)


def camera_gps_error(measured: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values,
                     jacobians: list[np.ndarray] | None, lever_arm_m: np.ndarray = np.zeros(3)) -> np.ndarray:
    """t(X) + R(X) l + b - fix, with X's Jacobian [-R [l]x, R] for GTSAM's right
    perturbation X Exp(xi) (rotation first) and the identity for b (l the receiver's
    lever arm in the camera's axes)."""
    camera_key, bias_key = this.keys()
    pose = values.atPose3(camera_key)
    bias = values.atPoint3(bias_key)
    R = pose.rotation().matrix()
    if jacobians is not None:
        jacobians[0] = np.hstack([-R @ _skew(lever_arm_m), R])
        jacobians[1] = np.eye(3)
    return pose.translation() + R @ lever_arm_m + bias - measured


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def camera_rtk_error(measured: np.ndarray, lever_arm_m: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values,
                     jacobians: list[np.ndarray] | None) -> np.ndarray:
    """t(X) + R(X) (l + a) - fix, a the antenna correction (a Point3, camera axes): X's
    Jacobian [-R [l + a]x, R] (GTSAM's right perturbation, rotation first), a's R."""
    camera_key, antenna_key = this.keys()
    pose = values.atPose3(camera_key)
    arm = lever_arm_m + values.atPoint3(antenna_key)
    R = pose.rotation().matrix()
    if jacobians is not None:
        jacobians[0] = np.hstack([-R @ _skew(arm), R])
        jacobians[1] = R
    return pose.translation() + R @ arm - measured


def camera_gps_factors(used: Sequence[CameraFix], options: SmootherOptions) -> gtsam.NonlinearFactorGraph:
    """The drone's fixes: the consumer ones with their bias chain (a prior on the first
    bias, a random walk between consecutive ones, one fix factor each), the absolute
    ones with the antenna correction's prior and one white fix factor each."""
    graph = gtsam.NonlinearFactorGraph()
    consumer = [fix for fix in used if not fix.absolute]
    rtk = [fix for fix in used if fix.absolute]
    if consumer:
        graph.add(gtsam.PriorFactorPoint3(keys.camera_gps_bias_key(consumer[0].bias_index), np.zeros(3),
                                          gtsam.noiseModel.Diagonal.Sigmas(np.array(options.camera_gps_bias_sigma_m))))
    walk = np.array(options.camera_gps_bias_walk_m_sqrt_s)
    for before, after in zip(consumer, consumer[1:]):
        root = math.sqrt(max((after.stamp_ns - before.stamp_ns) * 1e-9, 1e-6))
        graph.add(gtsam.BetweenFactorPoint3(keys.camera_gps_bias_key(before.bias_index),
                                            keys.camera_gps_bias_key(after.bias_index), np.zeros(3),
                                            gtsam.noiseModel.Diagonal.Sigmas(walk * root)))
    for fix in consumer:
        measured, z_known = _measured(fix.site_t)
        graph.add(gtsam.CustomFactor(_fix_noise(fix.sigma_m, z_known, options),
                                     [keys.camera_key(fix.frame), keys.camera_gps_bias_key(fix.bias_index)],
                                     partial(camera_gps_error, measured, lever_arm_m=np.array(fix.lever_arm_m, float))))
    if rtk:
        antenna = keys.camera_gps_bias_key(rtk[0].bias_index)
        sigma = max(rtk[0].lever_arm_sigma_m, KNOWN_LEVER_ARM_SIGMA_M)
        graph.add(gtsam.PriorFactorPoint3(antenna, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, sigma)))
    for fix in rtk:
        measured, z_known = _measured(fix.site_t)
        graph.add(gtsam.CustomFactor(_fix_noise(fix.sigma_m, z_known, options),
                                     [keys.camera_key(fix.frame), keys.camera_gps_bias_key(fix.bias_index)],
                                     partial(camera_rtk_error, measured, np.array(fix.lever_arm_m, float))))
    return graph


def initial_biases(used: Sequence[CameraFix], cameras: Mapping[int, gtsam.Pose3]) -> dict[int, np.ndarray]:
    """A first guess of every bias: the median of fix minus camera guess over the
    consumer fixes (the factors are linear in the bias, so one LM step refines it);
    zero for the antenna correction of the absolute fixes."""
    consumer = [fix for fix in used if not fix.absolute]
    out = {fix.bias_index: np.zeros(3) for fix in used if fix.absolute}
    if not consumer:
        return out
    offsets = []
    for fix in consumer:
        offset = fix.site_t - cameras[fix.frame].transformFrom(np.array(fix.lever_arm_m, float))
        offsets.append(np.where(np.isfinite(offset), offset, 0.0))
    median = np.median(np.array(offsets), axis=0)
    return {**out, **{fix.bias_index: median for fix in consumer}}
