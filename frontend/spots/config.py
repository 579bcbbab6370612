"""The spot detector's configuration: the lot's painted layout and every threshold of every stage.

`SpotDetectorConfig` holds the layout (`SpotGeometry`), the thresholds several
stages share, and one frozen dataclass per stage. Each field's name ends in its
unit:

- `_m`: metres on the ground (made pixels by `FrameContext.px`, with the frame's
  scale from the roof marker);
- `_px`: working-image pixels;
- `_gray`: gray levels of the 8-bit smooth image;
- `_deg`: degrees;
- `_line_widths`, `_spot_widths`, `_spacings`, `_segments`: multiples of a painted
  line's width, a spot's width, a row's measured separator spacing or the shortest
  segment;
- `_fraction`: a share (0..1); `_cos`: a cosine; counts have none.

The defaults are the values the detector is tuned with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields


def _check(config, rules=()) -> None:
    """Every number field of `config` finite and >= 0, and each (name, ok, expected)
    rule true; else ValueError naming the class and field."""
    for name, value in ((f.name, getattr(config, f.name)) for f in fields(config)):
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if number and not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{type(config).__name__}.{name}: expected finite numbers >= 0, got {value}")
    for name, ok, expected in rules:
        if not ok:
            raise ValueError(f"{type(config).__name__}.{name}: expected {expected}, got {getattr(config, name)}")


@dataclass(frozen=True)
class SpotGeometry:
    """The lot's painted layout, metres."""

    width_m: float = 2.5
    """Separator centre line to separator centre line."""
    depth_m: float = 5.0
    """The separators' free (entrance) ends to the back line's centre line."""
    line_width_m: float = 0.11
    """Nominal paint width (each line's own width is measured)."""

    def __post_init__(self):
        if not (1.5 <= self.width_m <= 6.0 and 3.0 <= self.depth_m <= 10.0):
            raise ValueError(f"spot size: expected 1.5..6 x 3..10 metres, got {self.width_m} x {self.depth_m}")
        if not 0.03 <= self.line_width_m <= 0.4:
            raise ValueError(f"line_width_m: expected 0.03..0.4 metres, got {self.line_width_m}")

    @property
    def inner_width_m(self) -> float:
        """Between the inner edges of a spot's two separators."""
        return self.width_m - self.line_width_m

    @property
    def inner_depth_m(self) -> float:
        """From the entrance to the back line's inner edge."""
        return self.depth_m - self.line_width_m / 2


@dataclass(frozen=True)
class LineConfig:
    """Edges of paint (skygraph.frontend.spots.lines): segments, the lot's directions, joining."""

    min_segment_m: float = 0.25
    """FastLineDetector segments shorter than this on the ground are dropped (and so
    are joined lines shorter than it)."""
    min_segment_px: int = 8
    """...and never shorter than this many pixels."""
    canny_thresholds_gray: tuple[float, float] = (40.0, 80.0)
    """FastLineDetector's Canny hysteresis thresholds, gray levels of the enhanced image."""
    fld_distance_px: float = 1.414
    """FastLineDetector's distance threshold: a point farther than this off a
    hypothesised segment ends it."""
    canny_aperture_px: int = 3
    """FastLineDetector's Sobel aperture for Canny (odd, pixels)."""
    min_contrast_gray: float = 12.0
    """Paint at least this much brighter (smooth image) than the asphalt beside it."""
    side_offset_line_widths: float = 0.35
    """The two sides of a segment are sampled this many nominal line widths off it..."""
    side_offset_min_px: float = 1.2
    """...at least this far..."""
    side_offset_max_px: float = 4.0
    """...and at most this far."""
    side_sample_fractions: tuple[float, ...] = (0.25, 0.5, 0.75)
    """Where along a segment (fractions of its length) its sides are sampled."""
    direction_bins: int = 90
    """Bins of the histogram of segment directions over 90 degrees (the lot's two
    directions are one modulo 90)."""
    direction_window_deg: float = 3.0
    """The lot's direction: the weighted mean of the directions this close to the histogram's peak."""
    angle_tolerance_deg: float = 3.0
    """Segments this far off the lot's two directions are not lines of the lot."""
    angled_min_fraction: float = 0.2
    """An angled lot (separators not square to their back line): the segments off the
    two square directions carry at least this share of the kept segments' weight
    (length x contrast)..."""
    angled_min_peak_fraction: float = 0.1
    """...and each of its directions (up to `angled_max_directions`: the back lines, and
    the separators of rows leaning either way) at least this share."""
    angled_max_directions: int = 3
    """Directions of an angled lot: its back lines' and one per lean of its rows' separators."""
    angled_min_separation_deg: float = 25.0
    """An angled lot's directions lie at least this far apart (modulo 180 degrees)."""
    join_offset_m: float = 0.04
    """Collinear segments: both endpoints within this of the joined line..."""
    join_offset_min_px: float = 1.5
    """...or within this many pixels."""
    join_refits: int = 3
    """A joined line is refitted to its members, and its members chosen again, this many times."""
    same_side_cos: float = 0.9
    """Segments join only with paint on the same side: their outward normals' cosine above this."""
    max_gap_m: float = 1.0
    """Longest break in a line's paint that is joined over (any gap mostly hidden is joined)."""
    hidden_gap_fraction: float = 0.5
    """A gap is hidden (by the car, past the border) when at least this share of it is not usable."""

    def __post_init__(self):
        low, high = self.canny_thresholds_gray
        _check(self, (
            ("min_segment_m", self.min_segment_m > 0, "> 0"),
            ("canny_thresholds_gray", 0 < low <= high, "0 < low <= high"),
            ("canny_aperture_px", self.canny_aperture_px in (3, 5, 7), "3, 5 or 7"),
            ("side_offset_min_px", self.side_offset_min_px <= self.side_offset_max_px, "<= side_offset_max_px"),
            ("side_sample_fractions", len(self.side_sample_fractions) >= 1
             and all(f <= 1 for f in self.side_sample_fractions), "fractions 0..1"),
            ("direction_bins", self.direction_bins >= 3, ">= 3"),
            ("angle_tolerance_deg", 0 < self.angle_tolerance_deg < 20, "0..20 degrees"),
            ("angled_min_fraction", 0 < self.angled_min_fraction <= 1, "0..1"),
            ("angled_min_peak_fraction", 0 < self.angled_min_peak_fraction <= 1, "0..1"),
            ("angled_max_directions", 2 <= self.angled_max_directions <= 4, "2..4"),
            ("angled_min_separation_deg", 2 * self.angle_tolerance_deg < self.angled_min_separation_deg < 90,
             "between twice angle_tolerance_deg and 90 degrees"),
            ("join_offset_m", self.join_offset_m > 0, "> 0"),
            ("join_refits", self.join_refits >= 1, ">= 1"),
            ("same_side_cos", self.same_side_cos <= 1, "0..1"),
            ("hidden_gap_fraction", self.hidden_gap_fraction <= 1, "0..1"),
        ))


@dataclass(frozen=True)
class StripeConfig:
    """Painted lines (skygraph.frontend.spots.stripes): pairs of antiparallel edge lines."""

    line_width_range_m: tuple[float, float] = (0.05, 0.25)
    """A painted line's width, from its two edges..."""
    min_width_px: float = 1.0
    """...and at least this many pixels."""
    antiparallel_cos: float = 0.95
    """Two edges of one line face away from each other: their outward normals' cosine below minus this."""
    min_overlap_fraction: float = 0.5
    """Two edges of one line overlap along it over at least this share of the shorter."""
    min_paint_fraction: float = 0.3
    """Share of a line's centre line the threshold must call paint."""
    probe_line_widths: float = 0.3
    """A line whose other edge is hidden: paint looked for this many nominal line widths inside its seen edge..."""
    probe_max_px: float = 1.5
    """...at most this many pixels inside."""
    partner_margin_px: float = 3.0
    """An edge's partner is hidden when, a nominal line width and this much further
    into the paint, the image is not usable (the line detector needs picture beyond an edge)..."""
    partner_hidden_fraction: float = 0.5
    """...along at least this share of the edge."""
    width_consensus_lines: int = 3
    """With at least this many lines whose both edges were seen, their median width is the lot's..."""
    max_wider_px: float = 1.0
    """...and a line wider than it by more than this..."""
    max_wider_fraction: float = 0.3
    """...and by more than this share of it is not a line of the lot (a car's trim, the kerb)."""

    def __post_init__(self):
        lo, hi = self.line_width_range_m
        _check(self, (
            ("line_width_range_m", 0 < lo < hi, "0 < min < max"),
            ("antiparallel_cos", self.antiparallel_cos <= 1, "0..1"),
            ("min_overlap_fraction", self.min_overlap_fraction <= 1, "0..1"),
            ("min_paint_fraction", self.min_paint_fraction <= 1, "0..1"),
            ("partner_hidden_fraction", self.partner_hidden_fraction <= 1, "0..1"),
        ))


@dataclass(frozen=True)
class SeparatorConfig:
    """Separators at back lines (skygraph.frontend.spots.separators)."""

    min_separator_m: float = 0.4
    """A separator is seen over at least this length (a car's trim is shorter)."""
    junction_gap_m: float = 0.5
    """A separator seen up to this short of the back line still meets it (a worn or
    faint last piece of paint): its back corners are where the edges meet. A larger
    gap gives a separator that truly ends short of the back line back corners off by
    the gap (tests/test_parking_merge.py's flight b)..."""
    junction_gap_extra_px: float = 1.0
    """...plus this many pixels."""
    back_reach_spot_widths: float = 0.5
    """A back line may end (worn, out of view) this many spot widths short of where a separator meets it."""
    end_search_m: float = 1.5
    """A separator that ends up to this short of its entrance is followed along its
    line for faint paint (an undetected last piece)..."""
    end_search_margin_px: float = 2.0
    """...up to this many pixels past the entrance tolerance."""
    overlong_search_m: float = 0.5
    """A stripe joined on past its entrance (a stain's or a shadow's edge in line
    with the paint): its paint's end is looked for from this short of the entrance
    to this past it (and the entrance tolerance)..."""
    overlong_past_above_asphalt_gray: float = 15.0
    """...and beyond that end the ground must be no brighter than the asphalt plus this
    (a parked car's light body along the line is)."""
    back_merge_offset_m: float = 0.05
    """Pieces of one back line found apart (a car over it): inner edges within this of each other..."""
    back_merge_offset_min_px: float = 2.0
    """...or within this many pixels..."""
    back_merge_angle_deg: float = 2.0
    """...and parallel to within this."""

    def __post_init__(self):
        _check(self, (("back_merge_angle_deg", self.back_merge_angle_deg < 90, "0..90 degrees"),))


@dataclass(frozen=True)
class RowConfig:
    """A back line's row (skygraph.frontend.spots.rows): the lattice of separators and the entrance line."""

    lattice_min_separators: int = 3
    """With at least this many separators on a back line, those off the lattice most
    of them share are dropped; with fewer, those closer than `same_place_spot_widths`
    to a better one."""
    same_place_spot_widths: float = 0.5
    """Separators closer than this many spot widths stand at one place of the row."""
    entrance_line_max_angle_deg: float = 5.0
    """A row's entrance line runs across its separators to within this (also for
    free ends and entrance pieces)."""
    robust_fit_min_ends: int = 5
    """With at least this many entrances, the row's entrance line is a robust fit; else a plain one."""
    entrance_bridge_m: float = 1.0
    """A separator whose paint stops up to this short of its row's entrance line
    still has its entrance corners, where its inner edges cross that line (paint
    worn through at the end)..."""
    bridge_overshoot_px: float = 2.0
    """...or runs up to this many pixels past it..."""
    bridge_view_line_widths: float = 0.5
    """...when the view goes on past the line by this many of the separator's widths..."""
    bridge_view_min_px: float = 3.0
    """...or at least this many pixels."""
    twin_max_spacing_m: float = 0.6
    """A double separator: two lines side by side at one place of the lattice, their
    centre lines at most this far apart, more than one and a half line widths..."""
    twin_width_tolerance_px: float = 1.5
    """...their widths within this of each other, seen alike (back line, entrance)..."""
    twin_asphalt_tolerance_gray: float = 20.0
    """...and the ground between them within this of the asphalt's level."""

    def __post_init__(self):
        _check(self, (
            ("lattice_min_separators", self.lattice_min_separators >= 2, ">= 2"),
            ("entrance_line_max_angle_deg", self.entrance_line_max_angle_deg < 90, "0..90 degrees"),
            ("robust_fit_min_ends", self.robust_fit_min_ends >= 2, ">= 2"),
        ))


@dataclass(frozen=True)
class FreeEndConfig:
    """Separators of a row whose back line is not seen (skygraph.frontend.spots.free_ends)."""

    min_length_segments: float = 2.0
    """A free separator is at least this many shortest segments long (and separators.min_separator_m)."""
    beside_spot_widths: float = 0.5
    """A stripe this close (spot widths) beside a separator found at its back line is a car's edge along it."""
    end_reach_m: float = 0.3
    """Faint paint may carry a free end on by up to this..."""
    end_max_gap_m: float = 0.1
    """...over gaps of at most this (no further: an end that wanders over asphalt
    could land on any row's line)."""
    parallel_max_angle_deg: float = 5.0
    """Separators whose ends are compared run parallel to within this."""
    single_neighbour_extra_px: float = 1.0
    """Beside a single neighbour a spot width over, a free end lies at its depth to
    within the entrance consistency plus this (perspective)."""
    neighbour_probe_m: float = 0.3
    """The row ends at a free end where its neighbour's entrance place, and this far
    from it towards the back line, is in view with no separator there."""
    asphalt_tolerance_gray: float = 20.0
    """A free end is paint on asphalt: beyond its end and along one of its sides,
    the ground within this of the asphalt's level..."""
    asphalt_side_fraction: float = 0.5
    """...along at least this share of that side..."""
    min_seen_fraction: float = 0.5
    """...where at least this share of the samples is in view."""
    aside_m: float = 0.15
    """Its sides are sampled this far off its edges..."""
    aside_min_px: float = 3.0
    """...or at least this many pixels..."""
    side_spacing_px: float = 2.0
    """...every this many pixels along it..."""
    min_side_samples: int = 5
    """...and at least this many times."""
    min_without_back_line: int = 3
    """With no back line in the frame, free ends count only when at least this many are
    found along entrance lines (one or two lines ending on asphalt may be a car's trim)."""

    def __post_init__(self):
        _check(self, (
            ("parallel_max_angle_deg", self.parallel_max_angle_deg < 90, "0..90 degrees"),
            ("asphalt_side_fraction", self.asphalt_side_fraction <= 1, "0..1"),
            ("min_seen_fraction", self.min_seen_fraction <= 1, "0..1"),
            ("side_spacing_px", self.side_spacing_px > 0, "> 0"),
            ("min_side_samples", self.min_side_samples >= 2, ">= 2"),
        ))


@dataclass(frozen=True)
class RootConfig:
    """Roots of hidden separators at the back line (skygraph.frontend.spots.roots), and
    how paint a line wide is read across a profile (profiles.root_at, also for entrance pieces)."""

    junction_gap_extra_spot_widths: float = 0.25
    """A separator that stops up to separators.junction_gap_m plus this many spot
    widths short of the back line (a car over the gap) meets it if its root is seen there."""
    own_search_line_widths: float = 0.5
    """Its root is looked for within this many line widths of its centre line..."""
    own_search_min_px: float = 1.5
    """...or at least this many pixels."""
    lattice_search_m: float = 0.1
    """At a lattice place, a root is looked for within this of the place..."""
    lattice_search_min_px: float = 3.0
    """...or at least this many pixels."""
    places_past_ends: int = 4
    """Lattice places are looked at up to this many past the back line's seen ends (a
    car may hide the back line there and leave an entrance piece in view)."""
    min_spacing_spot_widths: float = 0.8
    """The row's measured separator spacing must lie within this..."""
    max_spacing_spot_widths: float = 1.2
    """...and this many spot widths for its lattice to be used."""
    same_place_spacings: float = 0.5
    """A separator closer than this many spacings to a lattice place stands there."""
    min_contrast_gray: float = 20.0
    """No root is looked for where the back line's paint is less than this above the asphalt."""
    reach_line_widths: float = 2.0
    """Each row across a root is sampled out to the search half-width plus this many line widths..."""
    reach_margin_px: float = 3.0
    """...plus this many pixels."""
    first_row_px: float = 1.0
    """Rows across the root start this far from the back line's inner edge..."""
    row_step_px: float = 1.0
    """...step this far apart..."""
    rows_min_px: float = 6.0
    """...and run to this far..."""
    rows_line_widths: float = 2.5
    """...or this many line widths, whichever is farther."""
    min_peak_fraction: float = 0.3
    """A row counts when its brightest sample near the root stands this share of the
    back line's paint contrast above the asphalt (worn paint is dimmer)."""
    flank_px: float = 3.0
    """An edge is seen when the view goes on this far beyond it."""
    width_tolerance_line_widths: float = 0.3
    """Paint a line wide: its two edges a line width apart to within this many line widths..."""
    width_tolerance_min_px: float = 1.0
    """...or this many pixels."""
    lattice_edge_px: float = 1.5
    """One edge seen on the row's lattice: within this of where the lattice puts it..."""
    light_car_extra_px: float = 1.5
    """...with paint running on more than this past a line width (a light car's body)..."""
    dark_car_min_run_px: float = 1.0
    """...or a strip of paint at least this wide..."""
    dark_car_short_px: float = 1.0
    """...and at least this much narrower than a line..."""
    dark_car_past_px: float = 2.0
    """...with, this far past the strip's end..."""
    dark_car_below_asphalt_gray: float = 20.0
    """...the ground at least this much darker than the asphalt (a dark car's body)."""
    min_rows: int = 3
    """A root is seen in at least this many rows, in a straight line..."""
    straight_px: float = 1.0
    """...their centres within this of their median..."""
    first_row_max_px: float = 3.0
    """...the first of them at most this far from the back line."""

    def __post_init__(self):
        _check(self, (
            ("min_spacing_spot_widths", self.min_spacing_spot_widths <= 1 <= self.max_spacing_spot_widths,
             "<= 1 <= max_spacing_spot_widths"),
            ("min_peak_fraction", self.min_peak_fraction <= 1, "0..1"),
            ("row_step_px", self.row_step_px > 0, "> 0"),
            ("min_rows", self.min_rows >= 1, ">= 1"),
        ))


@dataclass(frozen=True)
class PieceConfig:
    """Entrance pieces of hidden separators (skygraph.frontend.spots.pieces)."""

    same_place_spot_widths: float = 0.5
    """A place with an entrance seen closer than this many spot widths needs no piece."""
    own_search_line_widths: float = 0.5
    """A separator's piece is looked for within this many line widths of its centre line..."""
    own_search_min_px: float = 2.0
    """...or at least this many pixels."""
    end_extra_px: float = 1.0
    """A piece ends on the row's entrance line to within the entrance consistency plus this."""
    asphalt_tolerance_gray: float = 20.0
    """Beyond a piece's end, the ground within this of the asphalt's level (not paint running on, not a car)."""


@dataclass(frozen=True)
class EndConfig:
    """Profiles along a painted line (skygraph.frontend.spots.profiles): where its paint ends."""

    coarse_step_px: float = 0.5
    """Sample spacing along a line when following its paint on (line_end)."""
    fine_step_px: float = 0.25
    """Sample spacing of the sub-pixel profiles (a line's end, a piece's end, rows across a root)."""
    centre_lateral_line_widths: tuple[float, ...] = (-0.2, 0.0, 0.2)
    """A line's centre profile: the mean of samples this many line widths off its centre line."""
    edge_lateral_line_widths: tuple[float, ...] = (0.2, 0.3, 0.4)
    """An edge's end profile: the mean of samples this many line widths inside the paint from the edge."""
    inside_line_widths: float = 3.0
    """A profile starts this many line widths inside the known paint..."""
    inside_min_px: float = 4.0
    """...or at least this many pixels."""
    known_paint_from_px: float = 1.0
    """The paint's level is taken from samples at least this far inside the known paint..."""
    paint_percentile: float = 80.0
    """...as this percentile of them."""
    min_contrast_gray: float = 6.0
    """Paint less than this above the asphalt beside it is not followed."""
    aside_line_widths: float = 3.0
    """Following paint on: the asphalt's level sampled this many line widths beside the line..."""
    aside_min_width_px: float = 2.0
    """...counting a line at least this wide."""
    run_level_divisor: float = 3.0
    """A sample is paint when it stands (paint - asphalt) / this above the asphalt (3: a third of the way)."""
    outside_line_widths: float = 4.0
    """A line's end profile runs this many line widths past the end..."""
    outside_min_px: float = 6.0
    """...or at least this many pixels..."""
    asphalt_outside_fraction: float = 0.6
    """...and the asphalt's level is taken beyond this share of that."""
    settle_line_widths: float = 0.3
    """A line's end is where the profile falls through the halfway level and stays
    below it for this many line widths..."""
    settle_min_px: float = 1.5
    """...or at least this many pixels (a fleck or a seam inside the paint dips and recovers)."""
    piece_past_line_widths: float = 3.0
    """An entrance piece's profile runs this many line widths past its expected end..."""
    piece_past_min_px: float = 6.0
    """...or at least this many pixels."""
    line_paint_samples: int = 64
    """A line's gray level is the median of this many samples along its centre line."""

    def __post_init__(self):
        _check(self, (
            ("coarse_step_px", self.coarse_step_px > 0, "> 0"),
            ("fine_step_px", self.fine_step_px > 0, "> 0"),
            ("paint_percentile", self.paint_percentile <= 100, "0..100"),
            ("run_level_divisor", self.run_level_divisor >= 1, ">= 1"),
            ("asphalt_outside_fraction", self.asphalt_outside_fraction <= 1, "0..1"),
            ("line_paint_samples", self.line_paint_samples >= 1, ">= 1"),
        ))


@dataclass(frozen=True)
class EdgeFitConfig:
    """Sub-pixel edge fits (skygraph.frontend.spots.subpixel)."""

    along_step_px: float = 1.0
    """Profiles across an edge are taken this far apart along it."""
    across_step_px: float = 0.5
    """Sample spacing across the edge."""
    reach_line_widths: float = 0.45
    """A profile runs this many line widths out onto the asphalt..."""
    reach_min_px: float = 2.0
    """...at least this many pixels..."""
    reach_max_px: float = 6.0
    """...and at most this many (and a line width into the paint)."""
    min_drop_contrast_fraction: float = 0.25
    """A profile's steepest fall must be at least this share of the edge's contrast
    per line width of paint..."""
    min_drop_gray_per_px: float = 0.5
    """...plus this many gray levels a pixel."""
    width_tolerance_line_widths: float = 0.25
    """A profile counts where the paint is a line wide (to its other edge) to within this many line widths..."""
    width_tolerance_min_px: float = 1.0
    """...or this many pixels..."""
    asphalt_contrast_fraction: float = 0.25
    """...or where the profile's far end lies within this share of the paint's contrast
    of the asphalt's level (paint meets asphalt there)..."""
    asphalt_tolerance_gray: float = 15.0
    """...or within this many gray levels of it."""
    min_samples: int = 5
    """An edge with fewer profiles that count is hidden (no fit)."""

    def __post_init__(self):
        _check(self, (
            ("along_step_px", self.along_step_px > 0, "> 0"),
            ("across_step_px", self.across_step_px > 0, "> 0"),
            ("reach_min_px", self.reach_min_px <= self.reach_max_px, "<= reach_max_px"),
            ("min_samples", self.min_samples >= 2, ">= 2"),
        ))


@dataclass(frozen=True)
class LineFitConfig:
    """The robust straight-line fit (skygraph.frontend.spots.geometry.robust_line)."""

    rounds: int = 3
    """At most this many fits, each without the samples the last one found off it."""
    inlier_sigmas: float = 3.0
    """A sample is off the line beyond this many residual sigmas (from the median absolute residual)..."""
    inlier_floor_px: float = 0.35
    """...and beyond this many pixels."""
    min_inliers: int = 5
    """A refit needs at least this many samples left."""

    def __post_init__(self):
        _check(self, (("rounds", self.rounds >= 1, ">= 1"), ("min_inliers", self.min_inliers >= 2, ">= 2")))


@dataclass(frozen=True)
class CornerConfig:
    """One spot's corners (skygraph.frontend.spots.corners)."""

    fit_margin_line_widths: float = 1.5
    """An edge is fitted from this many line widths away from the corner on (the
    other line's paint blurs the corner itself)..."""
    fit_margin_min_px: float = 2.0
    """...or at least this many pixels."""


@dataclass(frozen=True)
class EntranceLineConfig:
    """Lines across a row's entrance (skygraph.frontend.spots.entrance_lines)."""

    slack_line_widths: float = 0.3
    """A separator's paint ends within an entrance line to within this many line widths..."""
    slack_min_px: float = 1.5
    """...or this many pixels (and the line runs across the separator to within it)."""
    aisle_probe_m: float = 1.5
    """The aisle past an entrance: the ground out to this far past a line's end..."""
    asphalt_tolerance_gray: float = 20.0
    """...within this of the asphalt's level..."""
    min_seen_fraction: float = 0.5
    """...where at least this share of it is in view."""

    def __post_init__(self):
        _check(self, (("min_seen_fraction", self.min_seen_fraction <= 1, "0..1"),))


@dataclass(frozen=True)
class AssemblyConfig:
    """Spots from separators, duplicates merged (skygraph.frontend.spots.assemble)."""

    asphalt_tolerance_gray: float = 15.0
    """Plain asphalt: the ground's median within this of the asphalt's level."""
    lot_end_overrun_m: float = 0.3
    """A back line that runs on this far past a lone separator does not end the row there..."""
    lot_end_short_m: float = 0.15
    """...nor one whose seen end stops short of the separator by more than its width and this..."""
    lot_end_short_min_px: float = 2.0
    """...or this many pixels (the line detector stops a few pixels short of a square end)."""
    lot_end_probe_to_m: float = 0.6
    """Where the back line would run on, asphalt is looked for out to this far..."""
    grain_percentile: float = 90.0
    """...with this percentile of the samples..."""
    grain_above_asphalt_gray: float = 30.0
    """...at most this above the asphalt's level (grain, not even faded paint)."""
    row_end_probe_m: float = 0.3
    """A row ends at a separator seen only as its entrance piece where, a spot width
    along, this far from the entrance towards the back line shows plain asphalt."""
    min_confirmed_twins: int = 2
    """A frame shows double separators when at least this many twins agree on their
    pairs' spacing..."""
    twin_spacing_tolerance_m: float = 0.05
    """...to within this of their median (along the back line)."""
    pair_side_tolerance_fraction: float = 0.5
    """A lone line of a double separator lies half its pair's spacing off the row's
    lattice of pair centres, to within this share of that half spacing (else which
    line it is stays unknown and it bounds no spot)."""
    merge_centre_spot_widths: float = 0.3
    """Two halves of one spot found apart: completed outlines' centres within this many spot widths..."""
    merge_same_corner_px: float = 2.0
    """...and the corners they share within this many pixels."""

    def __post_init__(self):
        _check(self, (("grain_percentile", self.grain_percentile <= 100, "0..100"),
                      ("pair_side_tolerance_fraction", 0 < self.pair_side_tolerance_fraction <= 1, "0..1")))


@dataclass(frozen=True)
class SpotDetectorConfig:
    """The spot detector: the lot's layout, the thresholds several stages share, and one group per stage."""

    geometry: SpotGeometry = field(default_factory=SpotGeometry)
    size_tolerance_m: float = 0.35
    """The rectangle filter: separators a spot width apart to within this (and on a row's lattice)."""
    entrance_tolerance_m: float = 0.2
    """A separator's free end is an entrance corner when it lies within this of one
    spot depth from the back line (a worn end falls short of it)."""
    entrance_consistency_m: float = 0.05
    """A row's entrances lie on one line: an end farther than this off it is a worn
    end, not a corner..."""
    entrance_consistency_min_px: float = 1.5
    """...or farther than this many pixels."""
    view_clearance_m: float = 0.15
    """A line's end is where its paint stops only where the view goes on this far past it
    (else the image border or the car stopped it)..."""
    view_clearance_min_px: float = 3.0
    """...or at least this many pixels."""
    beyond_end_from_m: float = 0.1
    """Past a line's end, the asphalt is looked for from this far..."""
    beyond_end_from_min_px: float = 3.0
    """...(or at least this many pixels)..."""
    beyond_end_to_m: float = 0.5
    """...to this far."""
    refine: bool = True
    """Sub-pixel edge fits and the roots of hidden separators (else the joined FastLineDetector lines)."""
    lines: LineConfig = field(default_factory=LineConfig)
    stripes: StripeConfig = field(default_factory=StripeConfig)
    separators: SeparatorConfig = field(default_factory=SeparatorConfig)
    rows: RowConfig = field(default_factory=RowConfig)
    free_ends: FreeEndConfig = field(default_factory=FreeEndConfig)
    roots: RootConfig = field(default_factory=RootConfig)
    pieces: PieceConfig = field(default_factory=PieceConfig)
    ends: EndConfig = field(default_factory=EndConfig)
    edges: EdgeFitConfig = field(default_factory=EdgeFitConfig)
    line_fit: LineFitConfig = field(default_factory=LineFitConfig)
    corners: CornerConfig = field(default_factory=CornerConfig)
    entrance_lines: EntranceLineConfig = field(default_factory=EntranceLineConfig)
    assembly: AssemblyConfig = field(default_factory=AssemblyConfig)

    def __post_init__(self):
        _check(self, (
            ("size_tolerance_m", self.size_tolerance_m > 0, "> 0"),
            ("entrance_tolerance_m", self.entrance_tolerance_m > 0, "> 0"),
            ("entrance_consistency_m", self.entrance_consistency_m > 0, "> 0"),
            ("beyond_end_to_m", self.beyond_end_to_m > self.beyond_end_from_m, "> beyond_end_from_m"),
        ))
