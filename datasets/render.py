"""Exact rendering of planar scenes through a distorted camera.

For every output pixel (distorted, as the sensor sees it) the renderer knows
the undistorted ray through it: cv2.undistortPoints iterated to convergence on
the whole pixel grid, once per camera, so the image agrees with
cv2.projectPoints to ~1e-6 px. Each plane is then sampled through its
plane-induced homography (from the true K, R, t) in one resampling step: ray ->
plane point -> texel, with cv2.remap on a texture pre-filtered to about one
texel per sub-sample, on a grid of `supersample` x `supersample` sub-samples per
pixel, averaged (a box filter: exact area coverage at edges). Planes are
composited in painter's order (layer, then farthest first) with premultiplied
alpha, so a plane's edge lands where its projection says to well under 0.1 px.

A rolling shutter (the camera's readout_time_s > 0) is rendered exactly, not
as a warp of a global-shutter image: image row r is seen at the frame's time plus
r / height x readout, through the homography of the camera and of every surface
(moving ones too) posed at that instant; one 3x3 matrix per row and surface.

Then, as options, what a real camera adds: motion blur (renders averaged over
the exposure; each of them rolling when the shutter is), lens blur,
exposure/gain drift, sensor noise, JPEG compression.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from skygraph.datasets.scene import PinholeCamera, Scene, Surface, invert

#: Sub-samples per pixel per axis for marker-like surfaces (sharp edges). Powers
#: of two put the sub-samples exactly on cv2.remap's 1/32 px grid (3 is ~4x less exact).
DEFAULT_SUPERSAMPLE = 4
_COARSE_STEP_PX = 8
_NEAR_M = 1e-3


def undistorted_rays(camera: PinholeCamera, uv_px: np.ndarray) -> np.ndarray:
    """Nx2 normalised undistorted coordinates (x/z, y/z) of distorted pixels: the
    exact inverse of cv2.projectPoints (iterated until the reprojection is within
    1e-7 px), or of cv2.fisheye.projectPoints for a fisheye."""
    uv = np.ascontiguousarray(np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2))
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-7)
    if camera.is_fisheye:
        # Newton on theta (the eps is its step, radians): converged to ~1e-12 px over the image.
        xy = cv2.fisheye.undistortPoints(uv, camera.camera_matrix, camera.dist_coeffs.reshape(4, 1), R=np.eye(3),
                                         P=np.eye(3), criteria=(criteria[0], 60, 1e-12))
    else:
        xy = cv2.undistortPoints(uv, camera.camera_matrix, camera.dist_coeffs, criteria=criteria)
    return xy.reshape(-1, 2)


class PlanarRenderer:
    """Renders `Surface`s seen by one camera. Holds the camera's undistortion map
    (computed once: about a second at 4K), so make one per camera and reuse it."""

    def __init__(self, camera: PinholeCamera, supersample: int = DEFAULT_SUPERSAMPLE):
        if not 1 <= supersample <= 8:
            raise ValueError(f"supersample: expected 1..8 sub-samples per pixel per axis, got {supersample}")
        self.camera = camera
        self.supersample = int(supersample)
        W, H = camera.width_px, camera.height_px
        # Pixel centres from -1 to W (one beyond each border), so sub-samples of
        # edge pixels interpolate instead of extrapolating.
        u, v = np.meshgrid(np.arange(-1, W + 1, dtype=np.float64), np.arange(-1, H + 1, dtype=np.float64))
        rays = undistorted_rays(camera, np.column_stack([u.ravel(), v.ravel()]))
        self._rays = rays.reshape(H + 2, W + 2, 2).astype(np.float32)
        rows = np.unique(np.r_[np.arange(0, H + 2, _COARSE_STEP_PX), H + 1])
        cols = np.unique(np.r_[np.arange(0, W + 2, _COARSE_STEP_PX), W + 1])
        self._coarse_rays = self._rays[np.ix_(rows, cols)]
        self._coarse_u, self._coarse_v = np.meshgrid(cols - 1.0, rows - 1.0)
        self._coarse_margin = 2.0 * _COARSE_STEP_PX / min(camera.camera_matrix[0, 0], camera.camera_matrix[1, 1])
        self._coarse_bounds = (self._coarse_rays.reshape(-1, 2).min(axis=0) - self._coarse_margin,
                               self._coarse_rays.reshape(-1, 2).max(axis=0) + self._coarse_margin)

    # -- the whole frame ----------------------------------------------------

    def render(self, cam_T_site: np.ndarray, surfaces, background_bgr=(0.0, 0.0, 0.0)) -> np.ndarray:
        """HxWx3 float32 linear BGR (8-bit scale, not clipped) of the surfaces."""
        cam_T_site = np.asarray(cam_T_site, dtype=np.float64)
        image = np.empty((self.camera.height_px, self.camera.width_px, 3), dtype=np.float32)
        image[:] = np.asarray(background_bgr, dtype=np.float32)
        for surface in sorted(surfaces, key=lambda s: (s.layer, -self._depth(cam_T_site, s))):
            self._draw(image, cam_T_site, surface)
        return image

    def render_scene(self, scene: Scene, site_T_cam: np.ndarray, t_s: float) -> np.ndarray:
        """Every row at the one instant t_s (a global shutter, whatever the camera's readout)."""
        return self.render(invert(site_T_cam), scene.surfaces_at(t_s), scene.background_bgr)

    def render_rolling(self, scene: Scene, site_T_cam_at: Callable[[float], np.ndarray], t_s: float) -> np.ndarray:
        """The frame of time t_s as the camera's shutter records it: image row r (pixel
        centres at v = r) seen at t_s + camera.row_delay_s(r), the camera posed by
        site_T_cam_at and every surface by scene.surfaces_over at that instant, so a row
        is exactly that row of a global-shutter render at its own time. A global
        shutter (readout 0) is render_scene at t_s, bit for bit."""
        camera = self.camera
        if camera.readout_time_s == 0:
            return self.render_scene(scene, site_T_cam_at(t_s), t_s)
        H = camera.height_px
        times = t_s + camera.row_delay_s(np.arange(H))
        cam_T_site = invert(np.array([site_T_cam_at(float(t)) for t in times]))
        image = np.empty((H, camera.width_px, 3), dtype=np.float32)
        image[:] = np.asarray(scene.background_bgr, dtype=np.float32)
        tracks = scene.surfaces_over(times)
        tracks = [track for track, seen in zip(tracks, self._seen_by_some_row(cam_T_site, tracks)) if seen]
        mid = H // 2  # painter's order as at mid-readout

        def order(track):
            surface, site_T_plane = track
            centre = (site_T_plane if site_T_plane.ndim == 2 else site_T_plane[mid])[:3, 3]
            return surface.layer, -float(cam_T_site[mid, 2, :3] @ centre + cam_T_site[mid, 2, 3])

        for surface, site_T_plane in sorted(tracks, key=order):
            self._draw_rows(image, cam_T_site, surface, site_T_plane)
        return image

    def _seen_by_some_row(self, cam_T_site: np.ndarray, tracks) -> np.ndarray:
        """For each (surface, site_T_plane) of surfaces_over, False when at every row's
        pose all its corners lie in front of the camera and beyond one side of the
        image's rays (so no row sees it); the fixed surfaces all at once."""
        n = len(cam_T_site)
        R, t = cam_T_site[:, :3, :3], cam_T_site[:, :3, 3:4]
        seen = np.ones(len(tracks), dtype=bool)
        def corners(surface, site_T_plane):  # (3, 4) site corners, or (n, 3, 4) on a rig
            plane = np.column_stack([surface.corners_plane(), np.zeros(4)]).T
            return site_T_plane[..., :3, :3] @ plane + site_T_plane[..., :3, 3:4]

        fixed = [i for i, (_, site_T_plane) in enumerate(tracks) if site_T_plane.ndim == 2]
        if fixed:
            site = np.concatenate([corners(*tracks[i]) for i in fixed], axis=1)  # (3, 4 k)
            cam = np.swapaxes(R @ site + t, 1, 2).reshape(n, len(fixed), 4, 3)
            seen[fixed] = ~self._beyond_the_image(cam)
        for i, track in enumerate(tracks):
            if track[1].ndim == 3:
                seen[i] = not self._beyond_the_image(np.swapaxes(R @ corners(*track) + t, 1, 2)[:, None])[0]
        return seen

    def _beyond_the_image(self, cam: np.ndarray) -> np.ndarray:
        """(n rows, k surfaces, 4 corners, 3) camera points -> (k,): at every row, all
        four in front and beyond one side of the image's rays (with the ROI margin)."""
        lo, hi = self._coarse_bounds
        z = cam[..., 2]
        in_front = np.all(z > _NEAR_M, axis=-1)
        z = np.where(z > _NEAR_M, z, 1.0)
        x, y = cam[..., 0] / z, cam[..., 1] / z
        beyond = (np.all(x < lo[0], axis=-1) | np.all(x > hi[0], axis=-1) |
                  np.all(y < lo[1], axis=-1) | np.all(y > hi[1], axis=-1))
        return np.all(in_front & beyond, axis=0)

    @staticmethod
    def _depth(cam_T_site: np.ndarray, surface: Surface) -> float:
        return float(cam_T_site[2, :3] @ surface.site_T_plane[:3, 3] + cam_T_site[2, 3])

    # -- one plane ------------------------------------------------------------

    def _draw(self, image: np.ndarray, cam_T_site: np.ndarray, surface: Surface) -> None:
        cam_T_plane = cam_T_site @ surface.site_T_plane
        R, t = cam_T_plane[:3, :3], cam_T_plane[:3, 3]
        camera_height = -float(R[:, 2] @ t)  # the camera centre's z in the plane frame
        if abs(camera_height) < 1e-9 or (not surface.two_sided and camera_height < 0):
            return
        plane_to_ray = np.column_stack([R[:, 0], R[:, 1], t])  # [px, py, 1] -> camera point
        roi = self._roi(plane_to_ray, surface)
        if roi is None:
            return
        x0, y0, x1, y1 = roi
        S = surface.supersample or self.supersample
        rays = self._rays_in(x0, y0, x1, y1, S)

        ray_to_plane = np.linalg.inv(plane_to_ray)
        texels_across = S * self._px_per_m(rays, plane_to_ray, ray_to_plane) * surface.width_m
        texture, plane_to_texel, limit = _texture_for(surface, texels_across)
        M = plane_to_texel @ ray_to_plane
        M = M.astype(np.float32)
        if self._all_in_front(M, rays):
            sample = _remap(texture, cv2.perspectiveTransform(rays, M), limit)
        else:  # the plane's horizon is in the region: rays beyond it see nothing
            sample = _remap_beyond_horizon(texture, rays, M, limit)
        _composite(image, roi, sample, S)

    def _draw_rows(self, image: np.ndarray, cam_T_site: np.ndarray, surface: Surface, site_T_plane: np.ndarray) -> None:
        """One plane seen by a rolling shutter: image row r through the homography of
        cam_T_site[r] ((H, 4, 4)) and site_T_plane (4x4, or [r] of (H, 4, 4)), the
        sub-samples of a row sharing its instant; otherwise as _draw, step for step."""
        cam_T_plane = cam_T_site @ site_T_plane
        R, t = cam_T_plane[:, :3, :3], cam_T_plane[:, :3, 3]
        camera_height = -np.einsum("ri,ri->r", R[:, :, 2], t)
        drawn = np.abs(camera_height) >= 1e-9
        if not surface.two_sided:
            drawn &= camera_height >= 0
        if not drawn.any():
            return
        plane_to_ray = np.concatenate([R[:, :, :2], t[:, :, None]], axis=2)  # per row, [px, py, 1] -> camera point
        roi = self._roi_over(plane_to_ray[drawn], surface)
        if roi is None:
            return
        x0, y0, x1, y1 = roi
        S = surface.supersample or self.supersample
        rays = self._rays_in(x0, y0, x1, y1, S)

        drawn = drawn[y0:y1]
        if not drawn.any():  # the rows that face the plane lie outside the box its image needs
            return
        plane_to_ray = plane_to_ray[y0:y1].copy()
        plane_to_ray[~drawn] = np.eye(3)  # rows that do not see the plane: any invertible matrix, masked below
        ray_to_plane = np.linalg.inv(plane_to_ray)
        seen = np.flatnonzero(drawn)
        texels_across = S * surface.width_m * max(self._px_per_m(rays, plane_to_ray[k], ray_to_plane[k])
                                                  for k in {seen[0], seen[len(seen) // 2], seen[-1]})
        texture, plane_to_texel, limit = _texture_for(surface, texels_across)
        M = plane_to_texel @ ray_to_plane
        M = M.astype(np.float32)
        # As _all_in_front for every row's matrix: the border's least 1/depth is at a vertex of its hull.
        border = cv2.convexHull(np.concatenate([rays[0], rays[-1], rays[:, 0], rays[:, -1]])).reshape(-1, 2)
        if np.all((border @ M[seen, 2, :2].T + M[seen, 2, 2]) > 0):
            maps = np.empty(rays.shape, dtype=np.float32)
            for k in range(len(drawn)):
                if drawn[k]:
                    maps[k * S:(k + 1) * S] = cv2.perspectiveTransform(rays[k * S:(k + 1) * S], M[k])
                else:
                    maps[k * S:(k + 1) * S] = -10.0  # beyond the texture: transparent
            sample = _remap(texture, maps, limit)
        else:
            sample = _remap_beyond_horizon(texture, rays, np.repeat(M, S, axis=0)[:, None], limit,
                                           np.repeat(drawn, S)[:, None])
        _composite(image, (x0, y0, x1, y1), sample, S)

    @staticmethod
    def _all_in_front(M: np.ndarray, rays: np.ndarray) -> bool:
        """Whether every ray of the region meets the plane in front of the camera.
        1/depth is affine in ray coordinates, so its minimum over the region lies on
        the region's border."""
        border = np.concatenate([rays[0], rays[-1], rays[:, 0], rays[:, -1]])
        return bool(np.all(border @ M[2, :2] + M[2, 2] > 0))

    def _rays_in(self, x0: int, y0: int, x1: int, y1: int, S: int) -> np.ndarray:
        """Undistorted rays at the S x S sub-sample centres of pixels [x0, x1) x [y0, y1).

        Bilinear between pixel centres of the exact map: the map is so smooth that
        this is exact to ~1e-5 px. (remap places sub-samples on a 1/32 px grid:
        exact for S = 2 and 4, and symmetric about the pixel centre for S = 3.)"""
        if S == 1:
            return self._rays[y0 + 1:y1 + 1, x0 + 1:x1 + 1]
        offsets = (np.arange(S, dtype=np.float32) + 0.5) / S - 0.5
        us = (np.arange(x0, x1, dtype=np.float32)[:, None] + offsets[None, :]).ravel() + 1.0
        vs = (np.arange(y0, y1, dtype=np.float32)[:, None] + offsets[None, :]).ravel() + 1.0
        map_x = np.broadcast_to(us[None, :], (len(vs), len(us))).astype(np.float32)
        map_y = np.broadcast_to(vs[:, None], (len(vs), len(us))).astype(np.float32)
        return cv2.remap(self._rays, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def _roi(self, plane_to_ray: np.ndarray, surface: Surface):
        """Pixel box [x0, y0, x1, y1) that holds the plane's image, or None."""
        corners = surface.corners_plane()
        points = (plane_to_ray @ np.column_stack([corners, np.ones(4)]).T).T
        polygon = _clip_near(points, _NEAR_M)
        if len(polygon) < 3:
            return None
        return self._box(polygon[:, :2] / polygon[:, 2:3])

    def _roi_over(self, plane_to_ray: np.ndarray, surface: Surface):
        """Pixel box that holds the plane's image under every one of a stack of poses
        ((n, 3, 3) plane_to_ray: the union over a rolling shutter's readout), or None:
        the coarse grid's pixels within the margin of the rays' bounding box."""
        corners = np.column_stack([surface.corners_plane(), np.ones(4)]).T
        points = np.swapaxes(plane_to_ray @ corners, 1, 2)  # (n, 4, 3) camera points
        if np.all(points[..., 2] >= _NEAR_M):
            xy = (points[..., :2] / points[..., 2:3]).reshape(-1, 2)
        else:  # clipped by the near plane: every 16th pose, the box's margins cover the rest
            picks = np.unique(np.r_[np.arange(0, len(points), 16), len(points) - 1])
            clipped = [_clip_near(points[k], _NEAR_M) for k in picks]
            clipped = [c[:, :2] / c[:, 2:3] for c in clipped if len(c) >= 3]
            if not clipped:
                return None
            xy = np.concatenate(clipped)
        lo, hi = xy.min(axis=0) - self._coarse_margin, xy.max(axis=0) + self._coarse_margin
        rx, ry = self._coarse_rays[..., 0], self._coarse_rays[..., 1]
        return self._pixel_box((rx >= lo[0]) & (rx <= hi[0]) & (ry >= lo[1]) & (ry <= hi[1]))

    def _box(self, xy: np.ndarray):
        """Pixel box [x0, y0, x1, y1) around a convex polygon of rays (x/z, y/z), or None."""
        area2 = np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
        if area2 == 0:
            return None
        # Coarse grid points within a margin of the (convex) polygon, in ray space.
        rx, ry = self._coarse_rays[..., 0], self._coarse_rays[..., 1]
        inside = np.ones(rx.shape, dtype=bool)
        sign = 1.0 if area2 > 0 else -1.0
        for a, b in zip(xy, np.roll(xy, -1, axis=0)):
            edge = b - a
            length = math.hypot(edge[0], edge[1])
            if length == 0:
                continue
            # Signed distance to the left of the edge (inside for counter-clockwise).
            distance = sign * (edge[0] * (ry - a[1]) - edge[1] * (rx - a[0])) / length
            inside &= distance >= -self._coarse_margin
        return self._pixel_box(inside)

    def _pixel_box(self, inside: np.ndarray):
        """Pixel box [x0, y0, x1, y1) around the coarse grid points `inside`, padded by a
        grid step and cut to the image, or None."""
        if not inside.any():
            return None
        us, vs = self._coarse_u[inside], self._coarse_v[inside]
        W, H = self.camera.width_px, self.camera.height_px
        x0 = max(0, int(math.floor(us.min())) - _COARSE_STEP_PX)
        x1 = min(W, int(math.ceil(us.max())) + _COARSE_STEP_PX + 1)
        y0 = max(0, int(math.floor(vs.min())) - _COARSE_STEP_PX)
        y1 = min(H, int(math.ceil(vs.max())) + _COARSE_STEP_PX + 1)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def _px_per_m(self, rays: np.ndarray, plane_to_ray: np.ndarray, ray_to_plane: np.ndarray) -> float:
        """The largest image scale (pixels per metre on the plane) over a 5x5 grid of
        the region: the texture must be at least this fine everywhere it is seen."""
        h, w = rays.shape[:2]
        grid = rays[np.linspace(0, h - 1, 5).round().astype(int)][:, np.linspace(0, w - 1, 5).round().astype(int)]
        d = np.column_stack([grid.reshape(-1, 2), np.ones(25)])
        p = d @ ray_to_plane.T
        p = p[p[:, 2] > 0]
        if len(p) == 0:
            return 1.0
        p = p / p[:, 2:3]
        X = p @ plane_to_ray.T  # camera points on the plane
        Z = X[:, 2:3]
        scale = 0.0
        for k in (0, 1):
            dX = plane_to_ray[:, k]
            J = (dX[None, :2] * Z - X[:, :2] * dX[2]) / (Z * Z)
            scale = max(scale, float(np.max(np.linalg.norm(J, axis=1))))
        return scale * self.camera.focal_px


def _clip_near(points: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (camera coordinates) to z >= near."""
    out = []
    n = len(points)
    for i in range(n):
        a, b = points[i], points[(i + 1) % n]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            s = (near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


def _texture_for(surface: Surface, texels_across: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The surface's texture at about `texels_across`, the 3x3 from plane metres to its
    texel coordinates (texel centres at integers, the rectangle's edges at -0.5 and
    cols - 0.5), and the largest texel coordinate to pass remap (which keeps its
    fixed-point arithmetic in range)."""
    texture = surface.texture.image_for(texels_across)
    rows, cols = texture.shape[:2]
    plane_to_texel = np.array([[cols / surface.width_m, 0.0, cols / 2 - 0.5],
                               [0.0, -rows / surface.height_m, rows / 2 - 0.5],
                               [0.0, 0.0, 1.0]])
    return texture, plane_to_texel, 4.0 * max(rows, cols) + 16.0


def _remap(texture: np.ndarray, maps: np.ndarray, limit: float) -> np.ndarray:
    """The texture at texel coordinates `maps` (h x w x 2 float32, clipped in place), clear beyond it."""
    np.maximum(maps, -10.0, out=maps)
    np.minimum(maps, limit, out=maps)
    return cv2.remap(texture, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))


def _remap_beyond_horizon(texture: np.ndarray, rays: np.ndarray, M: np.ndarray, limit: float, keep=True) -> np.ndarray:
    """As _remap of the rays through ray -> texel matrix M (3x3, or one per sub-sample
    row: (rows, 1, 3, 3)) where the plane's horizon crosses the region: rays beyond it,
    and those not `keep`, see nothing."""
    x, y = rays[..., 0], rays[..., 1]
    w = M[..., 2, 0] * x + M[..., 2, 1] * y + M[..., 2, 2]  # 1 / depth along the ray
    in_front = (w > 0) & keep
    w = np.where(in_front, w, 1.0)
    map_x = np.where(in_front, (M[..., 0, 0] * x + M[..., 0, 1] * y + M[..., 0, 2]) / w, -10.0).clip(-10.0, limit).astype(np.float32)
    map_y = np.where(in_front, (M[..., 1, 0] * x + M[..., 1, 1] * y + M[..., 1, 2]) / w, -10.0).clip(-10.0, limit).astype(np.float32)
    return cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))


def _composite(image: np.ndarray, roi, sample: np.ndarray, S: int) -> None:
    """Lay a region's premultiplied sub-samples over the image: box-filtered to pixels, then 'over'."""
    x0, y0, x1, y1 = roi
    if S > 1:  # box filter: an exact block mean for an integer factor
        sample = cv2.resize(sample.astype(np.float32, copy=False), (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    target = image[y0:y1, x0:x1]
    if sample.dtype == np.uint8 and np.all(sample[..., 3] == 255):  # opaque (the ground): just copy
        target[:] = sample[..., :3]
        return
    sample = sample.astype(np.float32, copy=False)
    coverage = sample[..., 3:4] * (1.0 / 255.0)
    target *= 1.0 - coverage
    target += sample[..., :3]


# ---------------------------------------------------------------------------
# what a real camera adds


@dataclass(frozen=True)
class Degradations:
    """Image and scene degradations, all off by default (a clean render)."""

    sensor_noise_dn: float = 0.0
    """Read-noise sigma in 8-bit DN; shot noise grows with brightness (equal to it at mid grey)."""
    exposure_s: float = 0.0
    """Shutter time; > 0 averages renders over it (motion blur along the true image motion)."""
    gain_variation: float = 0.0
    """Relative amplitude of slow exposure/gain drift (auto exposure), e.g. 0.1."""
    jpeg_quality: int | None = None
    """JPEG round trip at this quality (1..100) before the video encoder."""
    optics_blur_px: float = 0.0
    """Gaussian lens blur sigma, pixels."""
    occluders: int = 0
    """Polygons lying over that many feature markers (leaves, tools, a boot)."""
    distractors: int = 0
    """Black squares and markers with ids not in the site, scattered on the ground."""

    def __post_init__(self):
        checks = (
            ("sensor_noise_dn", self.sensor_noise_dn >= 0), ("exposure_s", 0 <= self.exposure_s <= 0.5),
            ("gain_variation", 0 <= self.gain_variation < 1), ("optics_blur_px", 0 <= self.optics_blur_px <= 10),
            ("occluders", self.occluders >= 0), ("distractors", self.distractors >= 0),
            ("jpeg_quality", self.jpeg_quality is None or 1 <= self.jpeg_quality <= 100),
        )
        for name, ok in checks:
            if not ok:
                raise ValueError(f"{name}: out of range, got {getattr(self, name)}")


def blur_samples(camera: PinholeCamera, scene: Scene, site_T_cam_at: Callable[[float], np.ndarray],
                 t_s: float, exposure_s: float, step_px: float = 0.5, cap: int = 24) -> int:
    """Renders needed over the exposure so that no visible surface moves more than
    `step_px` between two of them (in the first row's exposure and, with a rolling
    shutter, in the last row's)."""
    if exposure_s <= 0:
        return 1
    mids = (t_s,) if camera.readout_time_s == 0 else (t_s, t_s + camera.readout_time_s)
    motions = [m for m in (_largest_motion_px(camera, scene, site_T_cam_at, t, exposure_s) for t in mids) if m is not None]
    if not motions:
        return 2
    return int(min(cap, max(2, math.ceil(max(motions) / step_px) + 1)))


def _largest_motion_px(camera: PinholeCamera, scene: Scene, site_T_cam_at: Callable[[float], np.ndarray],
                       t_s: float, exposure_s: float) -> float | None:
    """Largest image motion of a visible surface centre over [t - e/2, t + e/2]; None if none is visible."""
    times = (t_s - exposure_s / 2, t_s + exposure_s / 2)
    first, last = (scene.surfaces_at(t) for t in times)
    if len(first) != len(last):  # a scene leaving out what is not in view (parking's): pair them by name
        by_name = {s.name: s for s in last}
        first = [s for s in first if s.name in by_name]
        last = [by_name[s.name] for s in first]
    ends = []
    for t, surfaces in zip(times, (first, last)):
        cam_T_site = invert(site_T_cam_at(t))
        centres = np.array([s.site_T_plane[:3, 3] for s in surfaces]).reshape(-1, 3)
        ends.append((camera.project(centres, cam_T_site), camera.depth(centres, cam_T_site)))
    (uv0, z0), (uv1, z1) = ends
    visible = (z0 > 0) & (z1 > 0) & (np.abs(uv0[:, 0] - camera.width_px / 2) < camera.width_px) & \
              (np.abs(uv0[:, 1] - camera.height_px / 2) < camera.height_px)
    if not visible.any():
        return None
    return float(np.max(np.linalg.norm(uv1[visible] - uv0[visible], axis=1)))


def render_exposure(renderer: PlanarRenderer, scene: Scene, site_T_cam_at: Callable[[float], np.ndarray],
                    t_s: float, exposure_s: float = 0.0) -> np.ndarray:
    """The scene as a shutter open over [t - e/2, t + e/2] records it: renders at
    evenly spread instants, averaged. The truth belongs to the mid-exposure time t.
    With a rolling shutter (the camera's readout_time_s) each of them is rolling
    (render_rolling): row r's exposure is centred on t + camera.row_delay_s(r)."""
    samples = blur_samples(renderer.camera, scene, site_T_cam_at, t_s, exposure_s)
    if samples <= 1:
        return renderer.render_rolling(scene, site_T_cam_at, t_s)
    total = None
    for k in range(samples):
        t = t_s + exposure_s * ((k + 0.5) / samples - 0.5)
        image = renderer.render_rolling(scene, site_T_cam_at, t)
        total = image if total is None else total + image
    return total / samples


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Round to the nearest 8-bit value, saturating (what the sensor's ADC does)."""
    h = image.shape[0]
    flat = np.ascontiguousarray(image, dtype=np.float32).reshape(h, -1)  # one channel, so the scalar adds to all
    return cv2.add(flat, 0.0, dtype=cv2.CV_8U).reshape(image.shape)


def finish_image(linear_bgr: np.ndarray, degradations: Degradations, gain: float, rng: np.random.Generator) -> np.ndarray:
    """From the rendered light to the 8-bit frame the camera stores: lens blur,
    gain, sensor noise, quantisation, JPEG."""
    image = linear_bgr
    if degradations.optics_blur_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), degradations.optics_blur_px)
    if gain != 1.0:
        image = image * np.float32(gain)
    if degradations.sensor_noise_dn > 0:
        read = degradations.sensor_noise_dn
        # Shot noise variance proportional to the signal, equal to the read noise's at mid grey.
        sigma = np.sqrt(read * read * (1.0 + np.clip(image, 0, None) / 128.0))
        image = image + sigma * rng.standard_normal(image.shape, dtype=np.float32)
    out = to_uint8(image)
    if degradations.jpeg_quality is not None:
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(degradations.jpeg_quality)])
        if ok:
            out = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return out
