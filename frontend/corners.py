"""Marker corners from the four sides' edges, not from the corners' neighbourhoods.

cv2.cornerSubPix looks at a window around each corner. On a marker that
window also holds the black border's inner edges and, on small markers, a good
part of the bits, whose gradients pull the corner towards the marker's centre,
the more the smaller the marker and the stronger the blur. The marker then
looks too small, and a rigid-size marker model reads every marker as farther
away than it is (docs/methods.md compares the refinements).

Here, as the AprilTag library's refine_edges does, each side is located along
its middle (the 15 % next to each corner left out, where the other side's edge
is) and the corners are where neighbouring side lines meet. A side's line is
fitted to the pixels themselves within 1.5 cells (at most 3 px, more for
strong blur) of it, not to interpolated profiles (whose smoothing depends on
where the side crosses the pixel grid), by a model of what each pixel sees:

- the black border from the edge to one cell in, the white quiet zone to one
  cell out, and beyond them the bit next to the border and the ground next to
  the quiet zone;
- blurred by a Gaussian (lens, motion over the exposure) and averaged over the
  pixel's footprint across the side (a box: a Gaussian alone misreads the
  linear ramp of a pixel straddling a sharp edge and moves a side lying along
  the pixel grid by up to 0.05 px).

A symmetric blur leaves a lone edge where it is, whatever its width; the
neighbouring edges matter on small markers, where a cell is 1.5 px and a
neighbour's blur reaches the edge: leaving them out moves the edge by up to a
tenth of a pixel, always the same way (white bits and a darker ground). The
black and white levels belong to the marker (one print, one light), the line
and the blur to a side, the bit and ground levels to each 1 px strip across
it (bits change along the side); the border cell's width across a side follows
from where the two sides across from each other lie. All of a marker's
unknowns are solved together (Levenberg-Marquardt, the strips' levels
eliminated first), after a rough line per side (where each strip is as dark
inside as light outside) has centred the bands. Strips that fit much worse
than the rest of their side (an occluder, a scratch) are dropped.

Lens distortion curves the sides: given the camera, pixel positions are
undistorted before the lines are fitted and the corners distorted back;
without it the lines are fitted in the image as given, which is exact for the
small markers the bias matters most for.

A side that does not fit (too few strips left, its band cut by the image
border, too little contrast, a quiet zone narrower than the model, a start
more than 1.5 cells off) leaves the input corners at its two ends, flagged.

Cost: the model and its derivatives are computed per pixel in single
precision over arrays with the pixels last, their sums in double; only the
band's pixels are taken from the image (row by row, in a linear stand-in for
the lens with a bound on its error), and each marker stops iterating once
settled.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from skygraph.frontend import lens as lens_model
from skygraph.frontend.types import CameraModel

#: Fraction of a side next to each corner left out.
CORNER_MARGIN = 0.15
#: Pixels up to 1.5 cells each side of the edge are fitted (the neighbouring
#: edges and half a cell beyond them), but no farther than this many pixels.
MAX_HALF_BAND_PX = 3.0
#: Strips across a side are about this wide, and at most this many (on longer
#: sides a strip this wide every few).
STRIP_PX = 1.0
MAX_STRIPS = 24
#: Levenberg-Marquardt iterations at most; strips that fit badly are dropped
#: before iterations REWEIGHT_AT (twice: once the worst are gone, those they
#: hid stand out). After the last reweighting a marker whose step moved no
#: line by more than SETTLED_PX is done (on sharp markers nearly all are after
#: one step).
ITERATIONS = 7
REWEIGHT_AT = (2, 4)
SETTLED_PX = 1e-3
#: A side fits when it keeps this fraction of its strips, with an RMS residual
#: within this fraction of its contrast (plus 3 levels for noise), a contrast
#: of at least MIN_CONTRAST levels and a blur narrower than its band.
MIN_STRIP_FRACTION = 0.5
MAX_RESIDUAL_OF_CONTRAST = 0.25
MIN_CONTRAST = 8.0
#: How far a refined corner may move from the input one, in cells: further
#: means the input was not this marker's corner or the lines are not its sides.
MAX_SHIFT_CELLS = 1.5
_SQRT_2_OVER_PI = float(np.sqrt(2.0 / np.pi))


@dataclass(frozen=True)
class EdgeCorners:
    """Corners of one marker refined on its edges."""

    corners_px: np.ndarray
    """4x2 corners, same order and pixel convention as the input (OpenCV's)."""
    refined: np.ndarray
    """4 booleans: corner k is where its two side lines meet (False: the input
    corner kept, because one of its sides did not fit)."""
    blur_px: np.ndarray
    """4 blur scales fitted per side (Gaussian sigma, pixels, beyond the pixel's own area); nan where not fitted."""
    residual: np.ndarray
    """4 RMS model residuals per side, 8-bit levels; nan where not fitted."""


def refine_corners_on_edges(gray: np.ndarray, corners_px: np.ndarray, cells_across: int,
                            camera: CameraModel | None = None) -> EdgeCorners:
    """Corners of one dark-bordered square marker on a light quiet zone, from its
    edges; see refine_markers_on_edges."""
    return refine_markers_on_edges(gray, [corners_px], cells_across, camera)[0]


def refine_markers_on_edges(gray: np.ndarray, corners_px: Sequence[np.ndarray] | np.ndarray, cells_across: int,
                            camera: CameraModel | None = None) -> tuple[EdgeCorners, ...]:
    """Corners of dark-bordered square markers on light quiet zones, from their edges.

    `gray`: the 8-bit (or float) single-channel image the corners were found in;
    `corners_px`: per marker 4x2 starting corners in OpenCV's order and pixel
    convention, good to about a cell; `cells_across`: marker cells across the
    black border's outer edge (bits + 2 border cells, e.g. 8 for 6x6 ArUco);
    `camera`: when given, sides are fitted as straight lines in the
    undistorted image. All markers of an image are fitted together (a call has
    a cost of its own besides each marker's, so make one call a frame); each
    marker's corners are its own (within 1e-6 px however they are grouped).
    """
    image = np.asarray(gray)
    if image.ndim != 2:
        raise ValueError(f"gray: expected a single-channel image, got shape {image.shape}")
    if len(corners_px) == 0:
        return ()
    start = np.asarray(corners_px, dtype=np.float64)
    if start.ndim != 3 or start.shape[1:] != (4, 2) or not np.all(np.isfinite(start)):
        raise ValueError(f"corners_px: expected 4x2 finite pixels per marker, got shape {start.shape}")
    if int(cells_across) != cells_across or cells_across < 3:
        raise ValueError(f"cells_across: expected an integer of at least 3 (bits plus two border cells), got {cells_across}")
    cells_across = int(cells_across)
    count = len(start)
    distorted = camera is not None and lens_model.has_distortion(camera)
    lens = _Lenses(camera, start) if distorted else None
    # Centre the bands on rough lines first: a band off-centre by the start's
    # error (OpenCV's unrefined corners lie 0.5-1 px inside) sees too little of
    # the ground beyond the quiet zone to model it, and biases the fit inwards.
    lines, ok, rough_blur, _ = _fit_sides(image, start, cells_across, lens, rough=True)
    centred = _meet(lines, ok, start, lens)
    lines, fitted, blur, residual = _fit_sides(image, centred, cells_across, lens, blur_guess=rough_blur)
    corners = _meet(lines, fitted, centred, lens)

    results = []
    for k in range(count):
        cell_px = _perimeter(start[k]) / (4 * cells_across)
        refined = fitted[k] & np.roll(fitted[k], 1)  # corner k joins side k-1 (into it) and side k (out of it)
        refined &= np.linalg.norm(corners[k] - start[k], axis=1) <= MAX_SHIFT_CELLS * cell_px
        results.append(EdgeCorners(np.where(refined[:, None], corners[k], start[k]), refined,
                                   np.where(fitted[k], blur[k], np.nan), np.where(fitted[k], residual[k], np.nan)))
    return tuple(results)


def _perimeter(c: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


class _Lenses:
    """Undistortion near each of m markers as a cubic polynomial in the pixel
    position, fitted to exactly undistorted points on a 5x5 grid over the
    marker (the distortion is smooth: within 1e-4 px there on the simulator's
    lens), and exact distortion back. One OpenCV call for all markers: a call
    per marker would cost more in overhead than in work."""

    def __init__(self, camera: CameraModel, corners: np.ndarray):
        self.camera = camera
        self.K = np.asarray(camera.camera_matrix, dtype=np.float64)
        m = len(corners)
        lo, hi = corners.min(axis=1) - 8.0, corners.max(axis=1) + 8.0
        self.centre, self.half_size = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1.0)
        steps = np.linspace(0.0, 1.0, 5)
        gx = lo[:, None, 0] + (hi - lo)[:, None, 0] * np.tile(steps, 5)[None]
        gy = lo[:, None, 1] + (hi - lo)[:, None, 1] * np.repeat(steps, 5)[None]
        grid = np.stack([gx, gy], axis=-1)  # m x 25 x 2
        ideal = lens_model.undistort_points(camera, grid.reshape(-1, 2), P=self.K).reshape(m, 25, 2)
        owner = np.repeat(np.arange(m), 25)
        basis = self._basis(grid.reshape(-1, 2), owner).reshape(m, 25, 10)
        self.coefficients = np.stack([np.linalg.lstsq(basis[k], ideal[k] - grid[k], rcond=None)[0] for k in range(m)])
        # How much undistortion stretches the pixel grid about each marker (root
        # of the Jacobian's determinant).
        step = 0.5
        probes = self.centre[:, None] + np.array([[step, 0.0], [-step, 0.0], [0.0, step], [0.0, -step]])
        moved = self.undistort(probes.reshape(-1, 2), np.repeat(np.arange(m), 4)).reshape(m, 4, 2)
        dx, dy = (moved[:, 0] - moved[:, 1]) / (2 * step), (moved[:, 2] - moved[:, 3]) / (2 * step)
        self.stretch = np.sqrt(np.abs(dx[:, 0] * dy[:, 1] - dx[:, 1] * dy[:, 0]))

    def _basis(self, points: np.ndarray, owner: np.ndarray) -> np.ndarray:
        x, y = ((points - self.centre[owner]) / self.half_size[owner]).T
        xx, xy, yy = x * x, x * y, y * y
        return np.column_stack([np.ones_like(x), x, y, xx, xy, yy, xx * x, xx * y, x * yy, yy * y])

    def undistort(self, points_px: np.ndarray, owner: np.ndarray) -> np.ndarray:
        """Undistorted positions of N points, each near marker owner[i] (owner
        sorted: one matrix product per marker's run of points)."""
        basis = self._basis(points_px, owner)
        moved = np.empty_like(points_px)
        bounds = np.searchsorted(owner, np.arange(len(self.coefficients) + 1))
        for k in np.flatnonzero(np.diff(bounds)):
            run = slice(bounds[k], bounds[k + 1])
            moved[run] = basis[run] @ self.coefficients[k]
        return points_px + moved

    def distort(self, ideal_px: np.ndarray) -> np.ndarray:
        return lens_model.distort_ideal_px(self.camera, ideal_px)


@dataclass
class _Bands:
    """The pixels near the four sides of each of m markers, packed in rows (4
    consecutive rows a marker, S = 4 m; padded to P, `mask` says which pixels
    are real), in each side's frame: t along it from its middle, u across it
    (outwards), in undistorted pixels when a lens is given."""

    markers: np.ndarray
    """Which of the input markers the rows belong to (the others were too small or off the image)."""
    t: np.ndarray
    u: np.ndarray
    values: np.ndarray
    strip: np.ndarray
    """Which strip across the side each pixel is in (0 at the side's start)."""
    mask: np.ndarray
    normal: np.ndarray
    """S x 2 outward unit normals, and unit directions along the sides."""
    along: np.ndarray
    middle: np.ndarray
    cell: np.ndarray
    """S widths of the border cell across each side."""
    half: np.ndarray
    """S half-widths of the bands."""
    width: np.ndarray
    """S pixel footprints across the sides (the extent along the nearer grid axis)."""
    complete: np.ndarray
    """S booleans: False when the image border cuts the band."""


def _bands(image: np.ndarray, corners: np.ndarray, cells_across: int, lens: "_Lenses | None",
           blur_guess: np.ndarray | None = None) -> _Bands | None:
    """The four sides' bands of m markers (corners m x 4 x 2), or None if all
    are too small or off the image. `blur_guess` (m x 4): a first guess of each
    side's blur, pixels, which widens a band to see the edge's whole rise."""
    h, w = image.shape
    m = len(corners)
    quads = corners if lens is None else lens.undistort(corners.reshape(-1, 2), np.arange(m).repeat(4)).reshape(m, 4, 2)
    ends = quads[:, [1, 2, 3, 0]]
    length = np.linalg.norm(ends - quads, axis=2)  # m x 4
    along = (ends - quads) / np.maximum(length, 1e-9)[..., None]
    middle = (quads + ends) / 2
    normal = np.stack([along[..., 1], -along[..., 0]], axis=-1)
    normal *= np.sign(np.sum(normal * (middle - quads.mean(axis=1, keepdims=True)), axis=2))[..., None]  # outwards
    # The border cell across side k is a cell of the two sides meeting it.
    cell = (length[:, [3, 0, 1, 2]] + length[:, [1, 2, 3, 0]]) / (2 * cells_across)
    half = np.minimum(1.5 * cell, MAX_HALF_BAND_PX)
    if blur_guess is not None:
        # Wide enough for the edge's rise (3 sigma), but not across the
        # neighbouring edges when the band stopped short of them.
        half = np.maximum(half, np.minimum(3.0 * np.nan_to_num(blur_guess, nan=0.0), cell))
    stretch = np.ones(m) if lens is None else lens.stretch
    live = np.flatnonzero(np.all(length >= 4.0, axis=1))
    if live.size == 0:
        return None
    S = 4 * live.size
    flat = lambda a: a[live].reshape(S, *a.shape[2:])  # noqa: E731
    along_s, normal_s, middle_s, cell_s, half_s = flat(along), flat(normal), flat(middle), flat(cell), flat(half)
    reach_s = (0.5 - CORNER_MARGIN) * flat(length)
    marker_s = live.repeat(4)
    # Each band's box in the image as given: its corners from the distorted
    # side, widened by the band (and a pixel more, for the lens's bend).
    a = corners[live].reshape(S, 2)
    b = corners[live][:, [1, 2, 3, 0]].reshape(S, 2)
    d = b - a
    d_length = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    n = np.stack([d[:, 1], -d[:, 0]], axis=1) / d_length[:, None]
    across_px = half_s / np.minimum(stretch[marker_s], 1.0) + 1.0
    across = across_px[:, None] * n
    box = np.stack([a + CORNER_MARGIN * d + across, a + CORNER_MARGIN * d - across,
                    b - CORNER_MARGIN * d + across, b - CORNER_MARGIN * d - across], axis=1)
    lo, hi = np.floor(box.min(axis=1)).astype(int), np.ceil(box.max(axis=1)).astype(int)
    # A band the image border cuts is not fitted.
    complete = np.all(lo >= 0, axis=1) & (hi[:, 0] <= w - 1) & (hi[:, 1] <= h - 1)
    lo, hi = np.clip(lo, 0, [w - 1, h - 1]), np.clip(hi, 0, [w - 1, h - 1])
    direction = d / d_length[:, None]
    centre = a + 0.5 * d  # the side's middle in the image as given

    def side_frame(x, y, side):
        """(t, u) of image pixels (x, y) in the frames of the sides `side`."""
        pixels = np.column_stack([x, y]).astype(np.float64)
        if lens is not None:
            pixels = lens.undistort(pixels, marker_s[side])
        rel_x, rel_y = pixels[:, 0] - middle_s[side, 0], pixels[:, 1] - middle_s[side, 1]
        return (rel_x * along_s[side, 0] + rel_y * along_s[side, 1],
                rel_x * normal_s[side, 0] + rel_y * normal_s[side, 1])

    # (t, u) as linear functions of the image pixel near each side (exact without
    # a lens) and a bound on their error: the box's pixels outside the band (most
    # of a slanted side's box) are ruled out row by row before the exact frame.
    if lens is None:
        zero = np.zeros((S, 1))
        t_linear, u_linear = np.hstack([zero, along_s]), np.hstack([zero, normal_s])
        error = np.full(S, 1e-6)
    else:
        t_linear, u_linear, error = _linear_side_frames(side_frame, centre, direction, n, d_length, across_px)
    gx, gy, owner = _band_pixels(centre, ((t_linear, reach_s + error), (u_linear, half_s + error)), lo, hi)
    values = image[gy, gx].astype(np.float64)
    t, u = side_frame(gx, gy, owner)
    reach = reach_s[owner]
    strips = np.clip(np.ceil(2 * reach / STRIP_PX), 3, MAX_STRIPS)
    position = (t + reach) / (2 * reach) * strips
    strip = np.clip(np.floor(position), 0, strips - 1)
    # Long sides: a strip of pixels every few, not all of them (as exact, cheaper).
    keep = (np.abs(t) <= reach) & (np.abs(u) <= half_s[owner]) & \
        (np.abs(position - strip - 0.5) * (2 * reach / strips) <= STRIP_PX / 2)
    row = owner[keep]
    counts = np.bincount(row, minlength=S)
    column = np.arange(row.size) - np.repeat(np.cumsum(counts) - counts, counts)
    P = max(int(counts.max()), 1)

    def packed(source, fill=0.0, dtype=np.float64):
        out = np.full((S, P), fill, dtype=dtype)
        out[row, column] = source
        return out

    return _Bands(live, packed(t[keep]), packed(u[keep]), packed(values[keep]), packed(strip[keep], 0, int),
                  packed(True, False, bool), normal_s, along_s, middle_s, cell_s, half_s,
                  np.max(np.abs(along_s), axis=1) * stretch[marker_s], complete)


def _linear_side_frames(side_frame, centre: np.ndarray, direction: np.ndarray, n: np.ndarray, length_px: np.ndarray,
                        across_px: np.ndarray):
    """Per side, (t, u) as linear functions of the image pixel about the side's
    middle in the image, `centre` (each S x 3: value there, d/dx, d/dy, by
    central differences of `side_frame`), and a bound on their error over the
    band's rectangle in the image (`across_px` either side, widened by
    _BAND_SLACK_PX): twice the largest at its corners, edge middles and ends,
    plus 0.01 px (the lens is smooth, the error quadratic)."""
    S = len(centre)
    probes = centre[:, None] + np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    along = (np.array([CORNER_MARGIN, 0.5, 1 - CORNER_MARGIN])[None] - 0.5) * length_px[:, None]
    along += np.array([-1.0, 0.0, 1.0])[None] * _BAND_SLACK_PX
    across = np.array([-1.0, 0.0, 1.0])[None] * (across_px + _BAND_SLACK_PX)[:, None]
    offsets = along[:, :, None, None] * direction[:, None, None] + across[:, None, :, None] * n[:, None, None]
    checks = centre[:, None] + offsets.reshape(S, 9, 2)
    points = np.concatenate([probes, checks], axis=1)  # S x 14 x 2
    side = np.repeat(np.arange(S), points.shape[1])
    t, u = (v.reshape(S, -1) for v in side_frame(points[..., 0].ravel(), points[..., 1].ravel(), side))
    linear = [np.stack([w[:, 0], (w[:, 1] - w[:, 2]) / 2, (w[:, 3] - w[:, 4]) / 2], axis=1) for w in (t, u)]
    rel = checks - centre[:, None]
    error = np.zeros(S)
    for w, f in zip((t, u), linear):
        guess = f[:, :1] + f[:, 1:2] * rel[..., 0] + f[:, 2:3] * rel[..., 1]
        error = np.maximum(error, np.abs(guess - w[:, 5:]).max(axis=1))
    return linear[0], linear[1], 2.0 * error + 0.01


#: The lens's error bound is measured over the band's rectangle in the image
#: widened by this many pixels (the band in the undistorted image lies within it).
_BAND_SLACK_PX = 2.0


def _band_pixels(centre: np.ndarray, slabs, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Columns, rows and owning band of the pixels of S bands' boxes (lo..hi,
    inclusive) inside every slab: (f, bound), f S x 3 a linear function of
    the pixel (value at `centre`, d/dx, d/dy) whose magnitude is at most
    `bound` (S); band by band, row by row, columns ascending (the boxes' order)."""
    rows = hi[:, 1] - lo[:, 1] + 1
    band = np.repeat(np.arange(len(centre)), rows)
    y = (lo[band, 1] + np.arange(band.size) - np.repeat(np.cumsum(rows) - rows, rows)).astype(np.float64)
    x_lo = lo[band, 0].astype(np.float64)
    x_hi = hi[band, 0].astype(np.float64)
    for f, bound in slabs:
        # On row y, f is c0 + c1 * x.
        c1 = f[band, 1]
        c0 = f[band, 0] + f[band, 2] * (y - centre[band, 1]) - c1 * centre[band, 0]
        high = bound[band]
        flat = np.abs(c1) < 1e-9
        safe = np.where(flat, 1.0, c1)
        e1, e2 = (-high - c0) / safe, (high - c0) / safe
        inside = np.abs(c0) <= high
        x_lo = np.maximum(x_lo, np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(e1, e2)))
        x_hi = np.minimum(x_hi, np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(e1, e2)))
    start = np.ceil(x_lo)
    count = np.maximum(np.floor(x_hi) - start + 1, 0).astype(int)
    run = np.repeat(np.arange(band.size), count)
    gx = (start[run] + np.arange(run.size) - np.repeat(np.cumsum(count) - count, count)).astype(int)
    return gx, y[run].astype(int), band[run]


def _fit_sides(image: np.ndarray, corners: np.ndarray, cells_across: int, lens: "_Lenses | None", rough: bool = False,
               blur_guess: np.ndarray | None = None):
    """Lines (n.p = d, undistorted pixels where a lens is given) of the sides of
    m markers (m x 4 x 3), whether each fitted, its blur and its RMS residual.
    `rough`: only the model fit's starting lines and blurs (_initial_line,
    _initial_blur); `blur_guess` (m x 4): such blurs, to size the bands."""
    m = len(corners)
    lines = np.zeros((m, 4, 3))
    ok = np.zeros((m, 4), dtype=bool)
    blur = np.full((m, 4), np.nan)
    rms = np.full((m, 4), np.nan)
    b = _bands(image, corners, cells_across, lens, blur_guess)
    if b is None:
        return lines, ok, blur, rms
    t, u, y, strip, mask = b.t, b.u, b.values, b.strip, b.mask
    strips = int(strip.max()) + 1
    S = len(t)
    if rough:
        ink, paper = _marker_levels(y, mask, u)
        offset, angle = _initial_line(t, u, y, mask, strip, strips, ink, paper, np.minimum(b.cell, b.half))
        sigma = _initial_blur(u, y, mask, ink, paper, np.minimum(b.cell, b.half), b.width)
        fits, residual = np.ones(S, dtype=bool), np.full(S, np.nan)
    else:
        (offset, angle), fits, sigma, residual = _fit_band(t, u, y, mask, strip, strips, b.cell, b.half, b.width,
                                                           cells_across)
    # Back from (offset, rotation) about each side's middle to n.p = d.
    rotated = b.normal * np.cos(angle)[:, None] - b.along * np.sin(angle)[:, None]
    lines[b.markers] = np.column_stack([rotated, np.sum(rotated * b.middle, axis=1) + offset]).reshape(-1, 4, 3)
    ok[b.markers] = (fits & b.complete & (mask.sum(axis=1) >= 8)).reshape(-1, 4)
    blur[b.markers], rms[b.markers] = sigma.reshape(-1, 4), residual.reshape(-1, 4)
    return lines, ok, blur, rms


def _normal(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The standard normal CDF (to 2e-4, tanh form: a third of erf's cost) and
    its derivative, the density (to 1e-3)."""
    a = z * z
    T = np.tanh(_SQRT_2_OVER_PI * z * (1.0 + 0.044715 * a))
    return 0.5 * (1.0 + T), (0.5 * _SQRT_2_OVER_PI) * (1.0 - T * T) * (1.0 + 0.134145 * a)


def _model(local: np.ndarray, levels: np.ndarray, t, u, strip, width):
    """Model values of the band pixels (S x P) and their derivatives: by the
    side's own unknowns (S x 6 x P: offset, rotation, ink, paper, blur, cell)
    and by their strip's bit and ground levels (S x 2 x P; `levels` S x 2 x
    strips). `width`: the pixel's footprint across the side.

    A pixel centred x from a unit step sees the step blurred by a Gaussian
    (sigma) and averaged over a box `width` wide across it: sigma (G(hi) -
    G(lo)) / width, with G(z) = z Phi(z) + phi(z) the antiderivative of Phi
    and lo, hi = (x -+ width / 2) / sigma. A pixel sees three steps, at
    x + cell, x and x - cell: their six ends go through the CDF as one array."""
    offset, angle = local[:, 0:1], local[:, 1:2]
    ink, paper, sigma, c = local[:, 2:3], local[:, 3:4], local[:, 4:5], local[:, 5:6]
    bit = np.take_along_axis(levels[:, 0], strip, axis=1)
    ground = np.take_along_axis(levels[:, 1], strip, axis=1)
    cos, sin = np.cos(angle), np.sin(angle)
    x = u * cos - t * sin - offset  # signed distance to the rotated, shifted line
    half_width = width / 2
    ends = np.stack([c + half_width, c - half_width, half_width, -half_width, half_width - c, -half_width - c], axis=1)
    z = (x[:, None, :] + ends) / sigma[:, None]  # S x 6 x P: (hi, lo) of each step
    Phi, phi = _normal(z)
    G = z * Phi + phi
    E = (G[:, 0::2] - G[:, 1::2]) * (sigma / width)[:, None]  # S x 3 x P
    e = (Phi[:, 0::2] - Phi[:, 1::2]) / width[:, None]  # dE / dx
    s = (phi[:, 0::2] - phi[:, 1::2]) / width[:, None]  # dE / dsigma
    weights = np.stack([ink - bit, np.broadcast_to(paper - ink, bit.shape), ground - paper], axis=1)
    value = bit + np.sum(weights * E, axis=1)
    we = weights * e
    slope = np.sum(we, axis=1)  # d value / d x
    J_local = np.stack([-slope, slope * (-u * sin - t * cos), E[:, 0] - E[:, 1], E[:, 1] - E[:, 2],
                        np.sum(weights * s, axis=1), we[:, 0] - we[:, 2]], axis=1)
    J_levels = np.stack([1.0 - E[:, 0], E[:, 2]], axis=1)
    return value, J_local, J_levels


def _fit_band(t, u, y, mask, strip, strips: int, cell: np.ndarray, half: np.ndarray, width: np.ndarray,
              cells_across: int):
    """Levenberg-Marquardt fit of the side model to the band pixels (S x P) of
    S / 4 markers' sides (4 consecutive rows a marker), grouped in strips
    (`strip`: 0..strips-1), each with its own bit and ground levels. The black
    and white levels belong to a marker (one print under one light), the line
    and the blur to a side; the border cell's width across side k follows from
    where sides k and k+2 lie (`cell`: its width at the start). Returns per side
    the line's (offset, rotation), whether it fitted, the blur and the RMS residual."""
    S = len(t)
    M = S // 4
    wd = width[:, None]
    ink, paper = _marker_levels(y, mask, u)
    reach = np.minimum(cell, half)
    offset, angle = _initial_line(t, u, y, mask, strip, strips, ink, paper, reach)
    sigma = _initial_blur(u, y, mask, ink, paper, reach, width)
    # Unknowns of a marker: ink, paper, then offset, rotation and blur of each side.
    theta = np.zeros((M, _MARKER))
    theta[:, 0], theta[:, 1] = ink[::4], paper[::4]
    sides = theta[:, 2:].reshape(M, 4, 3)
    sides[..., 0] = np.clip(offset, -0.9 * cell, 0.9 * cell).reshape(M, 4)
    sides[..., 1], sides[..., 2] = angle.reshape(M, 4), sigma.reshape(M, 4)
    T = _side_map(cells_across)
    Tt = T.transpose(0, 2, 1)
    base = np.zeros((S, _LOCAL))
    base[:, 5] = cell - np.einsum("kj,mj->mk", T[:, 5], theta).reshape(S)  # the start's cell at the start's offsets
    levels = np.stack([np.repeat(ink[:, None], strips, axis=1), np.repeat(paper[:, None], strips, axis=1)], axis=1)
    # One bincount sums every strip's terms (in double precision, in pixel order:
    # the padding's terms are zeros).
    slots = ((np.arange(S)[:, None, None] * 17 + np.arange(17)[None, :, None]) * strips + strip[:, None, :]).ravel()

    def strip_sums(terms):
        return np.bincount(slots, weights=terms.ravel(), minlength=S * 17 * strips).reshape(S, 17, strips)

    weight = mask.astype(_PIXEL)
    damping = np.full(M, 1e-3)
    active = np.ones(M, dtype=bool)
    t32, u32, y32, wd32 = t.astype(_PIXEL), u.astype(_PIXEL), y.astype(_PIXEL), wd.astype(_PIXEL)

    def local(theta):
        return base + (T @ theta.T).transpose(2, 0, 1).reshape(S, _LOCAL)

    def evaluate(theta, levels, weight):
        value, Jx, Jl = _model(local(theta).astype(_PIXEL), levels.astype(_PIXEL), t32, u32, strip, wd32)
        r = (y32 - value) * mask
        return _cost(weight, r, M), r, Jx, Jl

    cost, r, Jx, Jl = evaluate(theta, levels, weight)
    for iteration in range(ITERATIONS):
        if iteration in REWEIGHT_AT:
            # The model is where it was: only the cost changes with the weights.
            weight = _strip_weights(r, mask, strip, strips)
            cost = _cost(weight, r, M)
        wJx, wJl = Jx * weight[:, None], Jl * weight[:, None]
        # Products per pixel in single precision, their sums in double: a
        # marker's fit does not depend on the others it is batched with.
        Jx64, wJx64 = Jx.astype(np.float64), wJx.astype(np.float64)
        H_xx = wJx64 @ Jx64.transpose(0, 2, 1)
        g_x = (wJx64 @ r[..., None].astype(np.float64))[..., 0]
        # Per strip (S x 17 x strips): the side's unknowns against the bit
        # level (6) and the ground level (6); the levels' own 2 x 2 (3) and
        # gradient (2).
        terms = np.concatenate([wJx * Jl[:, :1], wJx * Jl[:, 1:], wJl * Jl, wJl[:, :1] * Jl[:, 1:],
                                wJl * r[:, None]], axis=1)
        sums = strip_sums(terms)
        a, c = sums[:, 0:6], sums[:, 6:12]
        g_l = sums[:, 15:17]
        # Levels a strip does not see (a neighbour beyond the band) have no
        # curvature and no gradient: the small absolute term (the level columns
        # are coverage fractions) keeps them in place.
        lm = damping.repeat(4)[:, None]
        l00, l11, l01 = sums[:, 12] * (1 + lm) + 1e-6, sums[:, 13] * (1 + lm) + 1e-6, sums[:, 14]
        det = l00 * l11 - l01 * l01
        i00, i11, i01 = (l11 / det)[:, None], (l00 / det)[:, None], (-l01 / det)[:, None]
        # The strips' levels eliminated first (Schur complement: the 2 x 2
        # inverses written out, the sums over strips one product per side),
        # then one 14 x 14 system per marker.
        H_xl_inv = np.concatenate([a * i00 + c * i01, a * i01 + c * i11], axis=2)  # S x 6 x 2 strips
        H_lx = np.concatenate([a, c], axis=2).transpose(0, 2, 1)  # S x 2 strips x 6
        reduced = (H_xx - H_xl_inv @ H_lx).reshape(M, 4, _LOCAL, _LOCAL)
        rhs = (g_x - (H_xl_inv @ g_l.reshape(S, 2 * strips, 1))[..., 0]).reshape(M, 4, _LOCAL)
        A = np.sum(Tt @ reduced @ T, axis=1)
        b = np.sum(Tt @ rhs[..., None], axis=1)[..., 0]
        diag = np.einsum("mii->mi", A)
        A += (damping[:, None] * diag + 1e-9 * np.maximum(diag.max(axis=1, keepdims=True), 1.0))[..., None] * np.eye(_MARKER)
        step = np.linalg.solve(A, b[..., None])[..., 0]
        moves = step[:, 2:].reshape(M, 4, 3)
        moves[..., 0] = np.clip(moves[..., 0], -0.5, 0.5)
        moves[..., 1] = np.clip(moves[..., 1], -0.05, 0.05)
        moves[..., 2] = np.clip(moves[..., 2], -0.3, 0.3)
        d_local = (T @ step.T).transpose(2, 0, 1).reshape(S, _LOCAL)
        rest = g_l - (H_lx @ d_local[..., None]).reshape(S, 2, strips)
        d_levels = np.stack([i00[:, 0] * rest[:, 0] + i01[:, 0] * rest[:, 1],
                             i01[:, 0] * rest[:, 0] + i11[:, 0] * rest[:, 1]], axis=1)
        trial = theta + step
        trial[:, 4::3] = np.clip(trial[:, 4::3], 0.05, 4.0)
        trial_levels = np.clip(levels + d_levels, -64.0, 320.0)
        new_cost, new_r, new_Jx, new_Jl = evaluate(trial, trial_levels, weight)
        better = (new_cost < cost) & active
        each = better.repeat(4)
        theta = np.where(better[:, None], trial, theta)
        levels = np.where(each[:, None, None], trial_levels, levels)
        cost = np.where(better, new_cost, cost)
        r = np.where(each[:, None], new_r, r)
        Jx = np.where(each[:, None, None], new_Jx, Jx)
        Jl = np.where(each[:, None, None], new_Jl, Jl)
        damping = np.where(better, np.maximum(damping / 4, 1e-7), damping * 8)
        # A marker is settled (and left as it is) when no accepted step moved a
        # line by more than SETTLED_PX; each on its own, so that a marker's corners
        # do not depend on the markers fitted with it.
        if iteration > REWEIGHT_AT[-1]:
            active &= better & (np.abs(moves[..., 0]).max(axis=1) > SETTLED_PX)
            if not active.any():
                break

    fitted = local(theta)
    used = weight > 0
    residual = np.sqrt(np.sum(used * r * r, axis=1, dtype=np.float64) / np.maximum(used.sum(axis=1), 1))
    contrast = fitted[:, 3] - fitted[:, 2]
    side_strip = np.arange(S)[:, None] * strips + strip
    strips_used = np.count_nonzero(np.bincount(side_strip[used], minlength=S * strips).reshape(S, strips), axis=1)
    strips_seen = np.count_nonzero(np.bincount(side_strip[mask], minlength=S * strips).reshape(S, strips), axis=1)
    ok = (contrast > MIN_CONTRAST) & (np.abs(fitted[:, 0]) < 0.9 * cell) & (fitted[:, 4] < half)
    ok &= strips_used >= np.maximum(3, MIN_STRIP_FRACTION * strips_seen)
    ok &= residual < MAX_RESIDUAL_OF_CONTRAST * contrast + 3.0
    return (fitted[:, 0], fitted[:, 1]), ok, fitted[:, 4], residual


#: Unknowns of a side's model, and of a marker (shared by its four sides).
_LOCAL, _MARKER = 6, 14
#: The model and its derivatives per pixel are computed in single precision
#: (half the time of double; its tanh CDF is good to 2e-4 anyway), their sums
#: and the steps in double: corners move by under 1e-4 px.
_PIXEL = np.float32


def _cost(weight: np.ndarray, r: np.ndarray, markers: int) -> np.ndarray:
    """Weighted sum of squared residuals per marker, in double precision."""
    return np.sum(weight * r * r, axis=1, dtype=np.float64).reshape(markers, 4).sum(axis=1)


def _side_map(cells_across: int) -> np.ndarray:
    """4 x 6 x 14: side k's own unknowns (offset, rotation, ink, paper, blur, its
    border cell's width) from its marker's 14 (ink, paper, then offset,
    rotation and blur of each side). The cell across side k is a cell of sides
    k-1 and k+1, which grow by as much as sides k and k+2 move out."""
    T = np.zeros((4, _LOCAL, _MARKER))
    for k in range(4):
        T[k, 0, 2 + 3 * k] = T[k, 1, 3 + 3 * k] = T[k, 4, 4 + 3 * k] = 1.0
        T[k, 2, 0] = T[k, 3, 1] = 1.0
        T[k, 5, 2 + 3 * k] = T[k, 5, 2 + 3 * ((k + 2) % 4)] = 1.0 / cells_across
    return T


def _marker_levels(y: np.ndarray, mask: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First black and white of each marker, repeated for its four sides: the
    10th percentile of its bands' inner halves and the 90th of their outer ones."""
    M = len(y) // 4

    def percentile(select, q):
        values = np.sort(np.where(select, y, np.inf).reshape(M, -1), axis=1)
        count = select.reshape(M, -1).sum(axis=1)
        index = np.round(q * np.maximum(count - 1, 0)).astype(int)
        picked = np.take_along_axis(values, index[:, None], axis=1)[:, 0]
        return np.where(count > 0, picked, 0.0).repeat(4)

    return percentile(mask & (u < 0), 0.1), percentile(mask & (u > 0), 0.9)


def _initial_line(t, u, y, mask, strip, strips: int, ink, paper, reach):
    """A first (offset, rotation) per side: in each strip the edge sits where the
    band within `reach` of the side is as dark inside as it is light outside
    (exact for a lone step; neighbours' blur moves it a little), and a straight
    line through the strips' edges, by least squares."""
    S = len(t)
    light = np.clip((y - ink[:, None]) / np.maximum(paper - ink, 1.0)[:, None], 0.0, 1.0)
    near = mask & (np.abs(u) <= reach[:, None])
    index = (np.arange(S)[:, None] * strips + strip)[near]
    count = np.bincount(index, minlength=S * strips).reshape(S, strips)
    dark = np.bincount(index, weights=(1.0 - light)[near], minlength=S * strips).reshape(S, strips)
    along = np.bincount(index, weights=t[near], minlength=S * strips).reshape(S, strips)
    seen = count > 0
    n = np.maximum(count, 1)
    edge = reach[:, None] * (2.0 * dark / n - 1.0)
    where = along / n
    w = seen.astype(np.float64)
    total = np.maximum(w.sum(axis=1), 1.0)
    t_mean = np.sum(w * where, axis=1) / total
    e_mean = np.sum(w * edge, axis=1) / total
    dt = where - t_mean[:, None]
    slope = np.sum(w * dt * (edge - e_mean[:, None]), axis=1) / np.maximum(np.sum(w * dt * dt, axis=1), 1e-9)
    # The model's edge lies at u = offset + angle * t for small angles (see _model).
    return e_mean - slope * t_mean, np.clip(np.arctan(slope), -0.2, 0.2)


def _initial_blur(u, y, mask, ink, paper, reach, width):
    """A first blur per side from how much of the band is neither black nor white:
    a Gaussian edge rises from 10 % to 90 % over 2.56 sigma (the pixel's box
    taken out)."""
    light = (y - ink[:, None]) / np.maximum(paper - ink, 1.0)[:, None]
    near = mask & (np.abs(u) <= reach[:, None])
    between = near & (light > 0.1) & (light < 0.9)
    rise = 2.0 * reach * between.sum(axis=1) / np.maximum(near.sum(axis=1), 1)
    total = rise / 2.56
    return np.sqrt(np.clip(total * total - width * width / 12.0, 0.05**2, 16.0))


def _strip_weights(r: np.ndarray, mask: np.ndarray, strip: np.ndarray, strips: int) -> np.ndarray:
    """1 for pixels of strips that fit like most of their side's strips, else 0:
    an occluder, a scratch or a neighbouring object spoils whole strips."""
    S = len(r)
    index = (np.arange(S)[:, None] * strips + strip)[mask]
    sums = np.bincount(index, weights=(r * r)[mask], minlength=S * strips).reshape(S, strips)
    counts = np.bincount(index, minlength=S * strips).reshape(S, strips)
    seen = counts > 0
    strip_rms = np.sqrt(sums / np.maximum(counts, 1))
    # The median over the strips a side has (unseen ones sorted to the end).
    ordered = np.sort(np.where(seen, strip_rms, np.inf), axis=1)
    middle = np.clip((seen.sum(axis=1) - 1) // 2, 0, strips - 1)
    typical = np.take_along_axis(ordered, middle[:, None], axis=1)
    good = seen & (strip_rms <= 3.0 * typical + 2.0)
    return (mask & np.take_along_axis(good, strip, axis=1)).astype(np.float64)


def _meet(lines: np.ndarray, fitted: np.ndarray, corners: np.ndarray, lens: _Lenses | None) -> np.ndarray:
    """Corner k of each marker where its sides k-1 and k meet (lines m x 4 x 3);
    the input corner where either is missing."""
    previous = np.roll(lines, 1, axis=1)
    det = previous[..., 0] * lines[..., 1] - previous[..., 1] * lines[..., 0]
    ok = fitted & np.roll(fitted, 1, axis=1) & (np.abs(det) > 1e-6)
    safe = np.where(ok, det, 1.0)
    x = (previous[..., 2] * lines[..., 1] - previous[..., 1] * lines[..., 2]) / safe
    y = (previous[..., 0] * lines[..., 2] - previous[..., 2] * lines[..., 0]) / safe
    meet = np.stack([x, y], axis=-1)
    if lens is not None:
        meet = lens.distort(meet.reshape(-1, 2)).reshape(meet.shape)
    return np.where(ok[..., None], meet, corners)
