"""Every noise model of the smoother, built from SmootherOptions and the site's sigmas.

Pose3 vectors (sigmas, tangents) are ordered as GTSAM orders them, here and
everywhere in estimation: rotation (rad, about x, y, z) then translation (m,
x, y, z), in the pose's body frame unless a factor says otherwise.

Units of the continuous-time models: white-noise-on-acceleration power
spectral densities q in m^2/s^3 (translation) and rad^2/s^3 (rotation), so
over an interval t the velocity std grows as sqrt(q t) and, with no
measurement, the position std as sqrt(q t^3 / 3).
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, MarkerDetection, Target
from skygraph.estimation.types import MotionNoise, SmootherOptions

#: Motion limits per Target.kind. Speeds are the top working speeds (pavers lay
#: at up to 1 m/s, rollers run at up to 2.5 m/s, cars park at walking pace);
#: the PSDs are (typical deceleration)^2 * 1 s, i.e. the speed may change by
#: about one typical deceleration per second at 1 sigma: a roller reverses from
#: 2 m/s in a few seconds, a paver barely changes speed.
DEFAULT_MOTION_NOISE = {
    "paver": MotionNoise(accel_psd_m2_s3=0.04, yaw_accel_psd_rad2_s3=0.002, max_speed_mps=1.0),
    "roller": MotionNoise(accel_psd_m2_s3=0.5, yaw_accel_psd_rad2_s3=0.02, max_speed_mps=2.5),
    "vehicle": MotionNoise(accel_psd_m2_s3=1.0, yaw_accel_psd_rad2_s3=0.05, max_speed_mps=3.0),
    "other": MotionNoise(accel_psd_m2_s3=2.0, yaw_accel_psd_rad2_s3=0.1, max_speed_mps=5.0),
}

#: Tilt, height and yaw rate of a flat-lying target barely change: small PSDs
#: (roll and pitch rad^2/s^3, z m^2/s^3) that keep the WNOA covariance full rank;
#: the planar priors hold those axes.
_OFF_PLANE_PSD = 1e-4

#: A printed marker is rigid to about 0.1 mm (print and flatness tolerance): the
#: 1-sigma of a corner about its place in the marker's frame. Tighter buys
#: nothing (0.1 mm is ~1 % of a corner's pixel noise on the ground at any
#: useful range) and costs conditioning: GTSAM's Cholesky declares a system
#: indeterminate when consecutive pivots differ by more than 2^18, and 1e-6 m
#: ties next to 5 cm survey priors did exactly that.
RIGID_SIGMA_M = 1e-4

#: An axis with this sigma carries no information in practice (a prior on a
#: subset of a pose's axes is a diagonal model with the free axes this loose).
FREE_SIGMA = 1e3

HUBER_K = 1.345
CAUCHY_K = 2.3849


def pose_sigmas(rotation_rad, translation_m) -> gtsam.noiseModel.Diagonal:
    """Diagonal Pose3 model from (rx, ry, rz) rad and (x, y, z) m sigmas."""
    sigmas = np.concatenate([np.broadcast_to(rotation_rad, 3), np.broadcast_to(translation_m, 3)]).astype(float)
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)


def corner_sigma_px(detection: MarkerDetection, options: SmootherOptions) -> float:
    """Corner 1-sigma of one detection (see `corner_sigma_for_perimeter_px`)."""
    return float(corner_sigma_for_perimeter_px(detection.perimeter_px, options))


def corner_sigma_for_perimeter_px(perimeter_px, options: SmootherOptions):
    """Corner 1-sigma of markers of these perimeters (a number or an array): the base
    sigma, grown as full / perimeter below `full_quality_perimeter_px` (fewer edge
    pixels, so a noisier sub-pixel fit)."""
    perimeter = np.maximum(perimeter_px, 1.0)
    return options.pixel_sigma_px * np.maximum(1.0, options.full_quality_perimeter_px / perimeter)


def corner_noise(sigma_px: float, options: SmootherOptions) -> gtsam.noiseModel.Base:
    """Isotropic 2-D pixel model of a corner projection, wrapped in the robust kernel."""
    base = gtsam.noiseModel.Isotropic.Sigma(2, sigma_px)
    if options.robust_kernel == "none":
        return base
    if options.robust_kernel == "huber":
        kernel = gtsam.noiseModel.mEstimator.Huber.Create(options.robust_k or HUBER_K)
    else:
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(options.robust_k or CAUCHY_K)
    return gtsam.noiseModel.Robust.Create(kernel, base)


def rigid_corner_noise(range_m: float) -> gtsam.noiseModel.Base:
    """A corner's bearing (2 rad) and range (m) from its marker's centre, sized so
    that it is RIGID_SIGMA_M in every direction."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([RIGID_SIGMA_M / range_m, RIGID_SIGMA_M / range_m, RIGID_SIGMA_M]))


def feature_translation_noise(sigma_m: float) -> gtsam.noiseModel.Base:
    """Survey prior on a feature marker's centre, site axes."""
    return gtsam.noiseModel.Isotropic.Sigma(3, sigma_m)


def feature_rotation_noise(options: SmootherOptions) -> gtsam.noiseModel.Base:
    """Flat on the ground (tight roll, pitch); yaw left to the corners."""
    tilt = options.feature_tilt_sigma_rad
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, options.feature_yaw_sigma_rad]))


def target_height_noise(options: SmootherOptions) -> gtsam.noiseModel.Base:
    """A target marker's centre: free in x, y, held at its height in z (site axes)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([FREE_SIGMA, FREE_SIGMA, options.target_height_sigma_m]))


def target_tilt_noise(options: SmootherOptions) -> gtsam.noiseModel.Base:
    """A target marker lies flat on its machine: tight roll, pitch, free yaw."""
    tilt = options.target_tilt_sigma_rad
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, FREE_SIGMA]))


def motion_noise_for(target: Target, options: SmootherOptions) -> MotionNoise:
    table = dict(DEFAULT_MOTION_NOISE)
    table.update(dict(options.motion_noise or ()))
    return table[target.kind]


def wnoa_psd(target: Target, options: SmootherOptions) -> np.ndarray:
    """6 PSDs of the target's body twist (rx ry rz rad^2/s^3, x y z m^2/s^3)."""
    motion = motion_noise_for(target, options)
    scale = options.motion_noise_scale
    return scale * np.array(
        [_OFF_PLANE_PSD, _OFF_PLANE_PSD, motion.yaw_accel_psd_rad2_s3,
         motion.accel_psd_m2_s3, motion.accel_psd_m2_s3, _OFF_PLANE_PSD]
    )


def initial_velocity_noise(target: Target, options: SmootherOptions) -> gtsam.noiseModel.Base:
    """Prior on a track's first twist: zero mean, the kind's top speed as 1-sigma; it
    fixes the velocity of a track seen in a single frame."""
    motion = motion_noise_for(target, options)
    yaw_rate = 0.5  # rad/s: machines turn slowly; a loose bound
    return gtsam.noiseModel.Diagonal.Sigmas(
        np.array([0.05, 0.05, yaw_rate, motion.max_speed_mps, motion.max_speed_mps, 0.05])
    )


def camera_walk_noise(dt_s: float, options: SmootherOptions) -> gtsam.noiseModel.Base:
    """Random walk between two camera poses dt_s apart (Pose3 between, body frame)."""
    root = math.sqrt(max(dt_s, 1e-6))
    return pose_sigmas(options.camera_rotation_walk_rad_sqrt_s * root, options.camera_translation_walk_m_sqrt_s * root)


def intrinsics_noise(camera: CameraModel, options: SmootherOptions) -> gtsam.noiseModel.Base:
    """Prior on the Cal3DS2 vector (fx fy s cx cy k1 k2 p1 p2) about camera.yaml."""
    if options.intrinsics_sigma is not None:
        sigmas = np.array(options.intrinsics_sigma, dtype=float)
    else:
        sigmas = np.array([
            0.01 * camera.fx, 0.01 * camera.fy, 1e-3,
            0.01 * camera.width_px, 0.01 * camera.width_px,
            0.02, 0.02, 0.002, 0.002,
        ])
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)
