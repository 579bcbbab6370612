"""Ground homographies between two frames as factors between their camera poses.

A HomographyObservation (skygraph.frontend.types) carries point pairs of the ground seen
in frames a and b. Each pair becomes a landmark on the road plane, in built-in
C++ factors:

    G(h, j)   the pair's ground point, site frame (Point3)
    PriorFactorPoint3(G, (., ., ground_plane_z_m))     z to ground_relief_sigma_m, x y free
    GenericProjectionFactorCal3DS2(uv_a, X(a), G)      Huber, ground_pixel_sigma_px
    GenericProjectionFactorCal3DS2(uv_b, X(b), G)      (GeneralSFMFactor2Cal3DS2 with K(0)
                                                        when the intrinsics are refined)

With X(a) known, a pair's ray from a meets the plane at one point and its
projection into b fixes two of X(b)'s six degrees of freedom: a few dozen
spread pairs fix X(b) as PnP on ground points would, scale included (the
plane's distance from X(a) sets it). The plane prior matters only for the
depth along near-parallel rays: 10 cm of road crown at 20 m changes a 0.3 m
baseline's scale by 0.5 %, 1.5 mm.

Why not H decomposed into a relative pose (BetweenFactorPose3): the
decomposition gives the translation over the plane's distance, a distance
that depends on X(a), itself a variable, so a between factor would freeze the
scale at the initial guess; and its covariance would have to be propagated
by hand from the point pairs, which the landmarks carry exactly.
Pairs are measured in distorted pixels (the lens model is in the factor);
moving equipment is masked out upstream (skygraph.frontend.homography.equipment_mask).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from skygraph.frontend.types import CameraModel, HomographyObservation
from skygraph.estimation import factors, keys, noise
from skygraph.estimation.types import SmootherOptions


@dataclass(frozen=True)
class GroundPairs:
    """The pairs of one homography as the graph uses them."""

    index: int
    """Position of the homography in the list given to the smoother (the G key's h)."""
    frame_a: int
    frame_b: int
    pixels_a: np.ndarray
    """Nx2 measured pixels in frame a, remapped for gtsam.Cal3DS2 (factors.cal3ds2_pixels)."""
    pixels_b: np.ndarray
    ideal_a: np.ndarray
    """Nx2 undistorted points on the normalised image plane of frame a (for initialisation)."""
    ideal_b: np.ndarray

    def landmark_keys(self) -> list[int]:
        return [keys.ground_point_key(self.index, j) for j in range(len(self.pixels_a))]


def ground_pairs(index: int, observation: HomographyObservation, camera: CameraModel, max_pairs: int) -> GroundPairs:
    """At most `max_pairs` of the observation's pairs (an even thinning of its
    spread subset), converted for the graph."""
    count = observation.pairs
    chosen = np.unique(np.linspace(0, count - 1, min(count, max_pairs)).round().astype(int)) if count else np.zeros(0, int)
    a, b = observation.inliers_a_px[chosen], observation.inliers_b_px[chosen]
    both = np.concatenate([a, b]) if count else np.zeros((0, 2))
    remapped = factors.cal3ds2_pixels(camera, both) if count else both
    ideal = factors.undistort_normalised(camera, both) if count else both
    n = len(chosen)
    return GroundPairs(index, observation.frame_a, observation.frame_b, remapped[:n], remapped[n:], ideal[:n], ideal[n:])


def ground_noise(options: SmootherOptions) -> gtsam.noiseModel.Base:
    """A pair's point: isotropic 2-D pixels, Huber (a pair on something that moved,
    or off the plane, is down-weighted, not trusted)."""
    base = gtsam.noiseModel.Isotropic.Sigma(2, options.ground_pixel_sigma_px)
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(noise.HUBER_K), base)


def plane_noise(options: SmootherOptions) -> gtsam.noiseModel.Base:
    """A ground landmark: free in x and y, on the plane to ground_relief_sigma_m."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([noise.FREE_SIGMA, noise.FREE_SIGMA, options.ground_relief_sigma_m]))


def homography_factors(
    pairs: GroundPairs, options: SmootherOptions, calibration: factors.Calibration | None
) -> gtsam.NonlinearFactorGraph:
    """The landmarks' plane priors, then each pair's two projections (a, b)
    consecutively. With calibration None the intrinsics are the variable K(0)."""
    graph = gtsam.NonlinearFactorGraph()
    on_plane = np.array([0.0, 0.0, options.ground_plane_z_m])
    model = ground_noise(options)
    prior = plane_noise(options)
    landmark_keys = pairs.landmark_keys()
    for key in landmark_keys:
        graph.add(gtsam.PriorFactorPoint3(key, on_plane, prior))
    for key, uv_a, uv_b in zip(landmark_keys, pairs.pixels_a, pairs.pixels_b):
        graph.push_back(factors.corner_projections(keys.camera_key(pairs.frame_a), [key], uv_a[None], model, calibration))
        graph.push_back(factors.corner_projections(keys.camera_key(pairs.frame_b), [key], uv_b[None], model, calibration))
    return graph


def pair_residuals_px(pairs: GroundPairs, values: gtsam.Values, options: SmootherOptions,
                      calibration: factors.Calibration | None) -> np.ndarray:
    """(N, 2) reprojection errors (pixels) in frames a and b of each pair; inf for
    a point behind its camera."""
    graph = homography_factors(pairs, options, calibration)
    first = len(pairs.pixels_a)  # after the plane priors
    out = np.empty((len(pairs.pixels_a), 2))
    for j in range(len(pairs.pixels_a)):
        for side in range(2):
            try:
                out[j, side] = float(np.linalg.norm(graph.at(first + 2 * j + side).unwhitenedError(values)))
            except RuntimeError:
                out[j, side] = float("inf")
    return out
