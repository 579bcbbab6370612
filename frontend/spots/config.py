"""The spot detector's configuration: the lot's painted layout and the detector's thresholds."""

from __future__ import annotations

from dataclasses import dataclass, field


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
class SpotDetectorConfig:
    geometry: SpotGeometry = field(default_factory=SpotGeometry)
    min_segment_m: float = 0.25
    """FastLineDetector segments shorter than this on the ground are dropped."""
    canny_thresholds: tuple[float, float] = (40.0, 80.0)
    """FastLineDetector's Canny hysteresis thresholds (on the enhanced image)."""
    min_contrast: float = 12.0
    """Paint at least this many gray levels (smooth image) above the asphalt beside it."""
    angle_tolerance_deg: float = 3.0
    """Segments this far off the lot's two directions are not lines of the lot."""
    join_offset_m: float = 0.04
    """Collinear segments: endpoints within this of the joined line (at least 1.5 px)."""
    max_gap_m: float = 1.0
    """Longest break in a line's paint that is joined over (larger when the car hides it)."""
    line_width_range_m: tuple[float, float] = (0.05, 0.25)
    """A painted line's width, from its two edges."""
    min_paint_fraction: float = 0.3
    """Share of a line's centre line the threshold must call paint."""
    size_tolerance_m: float = 0.35
    """The rectangle filter: spot width and depth within this of the nominal size."""
    entrance_tolerance_m: float = 0.2
    """A separator's free end is an entrance corner when it lies within this of
    one spot depth from the back line (a worn end falls short of it)."""
    entrance_consistency_m: float = 0.05
    """With three or more entrances on a back line, one farther than this from their
    median depth is a worn end, not a corner."""
    min_separator_m: float = 0.4
    """A separator is seen over at least this length (a car's trim is shorter)."""
    end_search_m: float = 1.5
    """A separator that ends up to this short of its entrance is followed along
    its line for faint paint (an undetected last piece)."""
    entrance_bridge_m: float = 1.0
    """A separator whose paint stops up to this short of its row's entrance line (the
    line through the other separators' ends) still has its entrance corners, where its
    inner edges cross that line (paint worn through at the end)."""
    junction_gap_m: float = 0.5
    """A separator seen up to this short of the back line still meets it (a worn
    or faint last piece of paint): its back corners are where the edges meet. At
    1.0 m a separator that truly ends short of the back line got back corners 0.3 m
    off (tests/test_parking_merge.py's flight b)."""
    refine: bool = True
    """Sub-pixel edge fits (else the joined FastLineDetector lines)."""

    def __post_init__(self):
        lo, hi = self.line_width_range_m
        checks = (
            ("min_segment_m", self.min_segment_m > 0, "> 0"),
            ("min_contrast", self.min_contrast >= 0, ">= 0"),
            ("angle_tolerance_deg", 0 < self.angle_tolerance_deg < 20, "0..20 degrees"),
            ("join_offset_m", self.join_offset_m > 0, "> 0"),
            ("max_gap_m", self.max_gap_m >= 0, ">= 0"),
            ("line_width_range_m", 0 < lo < hi, "0 < min < max"),
            ("min_paint_fraction", 0 <= self.min_paint_fraction <= 1, "0..1"),
            ("size_tolerance_m", self.size_tolerance_m > 0, "> 0"),
            ("entrance_tolerance_m", self.entrance_tolerance_m > 0, "> 0"),
            ("junction_gap_m", self.junction_gap_m >= 0, ">= 0"),
            ("end_search_m", self.end_search_m >= 0, ">= 0"),
            ("entrance_bridge_m", self.entrance_bridge_m >= 0, ">= 0"),
            ("min_separator_m", self.min_separator_m >= 0, ">= 0"),
            ("entrance_consistency_m", self.entrance_consistency_m > 0, "> 0"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise ValueError(f"{name}: expected {expected}, got {getattr(self, name)}")
