"""Parking spots in one pre-processed frame: their inner corners, sub-pixel.

    found = detect_spots(ground, SpotDetectorConfig())   # ground: skygraph.frontend.preprocess.Preprocessed
    for spot in found.spots: spot.corner_index, spot.corners_px   # working pixels

The parking thesis's chain, its contour stage replaced by lines joined across
worn paint, one module per stage (detect.py runs them in order):

1. lines: line segments (FastLineDetector on the enhanced image), the side
   their paint is on, the lot's directions (two at right angles, or an angled
   lot's back lines and leaning separators), collinear segments joined into
   edge lines across breaks in the paint.
2. stripes: painted lines, pairs of antiparallel edge lines a line's width
   apart with paint between them.
3. separators: stripes that meet a perpendicular back line's inner edge, or
   end one spot depth from it (the rectangle filter, in metres: the scale
   comes from the roof marker).
4. rows: per back line, the separators on the row's lattice of spot widths;
   the row's entrance line, on which every entrance lies (an end short of it
   is worn paint).
5. roots and pieces: separators a parked car stands over, seen only by their
   root at the back line or their last piece at the entrance line where the
   row's lattice puts one.
6. free_ends: rows whose back line is out of view or under parked cars,
   found by their separators' free ends on one entrance line.
7. entrance_lines: separators whose paint ends in a line across the entrance
   (closed boxes): that line, and which end is the entrance (the aisle's
   asphalt lies past it; separators.py asks when a separator meets lines at
   both ends).
8. corners and assemble: each spot's inner corners where its lines are seen
   up to them (at a line across the entrance, on that line's inner edge),
   sub-pixel (subpixel, profiles), spots between separators a spot width
   apart or beside a lone one, halves of one spot merged.

Every threshold is in `SpotDetectorConfig` (config.py), with its unit in its
name; each stage reads one frame's images, scale, asphalt level and line
width through a `FrameContext` (context.py).

Corner numbering (skygraph.frontend.types.SpotObservation): 0 entrance-left,
1 entrance-right, 2 back-right, 3 back-left, as a driver entering the spot
sees them. Pixels are the undistorted working image's, (u, v) with v down and
OpenCV's pixel centres; the working image is a nadir view whose pixels show
the ground mirrored, so the driver's left of an image direction (du, dv) is
(dv, -du).
"""

from skygraph.frontend.spots.config import (
    AssemblyConfig, CornerConfig, EdgeFitConfig, EndConfig, EntranceLineConfig, FreeEndConfig, LineConfig,
    LineFitConfig, PieceConfig, RootConfig, RowConfig, SeparatorConfig, SpotDetectorConfig, SpotGeometry, StripeConfig,
)
from skygraph.frontend.spots.detect import detect_spots
from skygraph.frontend.spots.detections import DetectedSpot, SpotDetections

__all__ = [
    "AssemblyConfig", "CornerConfig", "DetectedSpot", "EdgeFitConfig", "EndConfig", "EntranceLineConfig",
    "FreeEndConfig", "LineConfig", "LineFitConfig", "PieceConfig", "RootConfig", "RowConfig", "SeparatorConfig",
    "SpotDetections", "SpotDetectorConfig", "SpotGeometry", "StripeConfig", "detect_spots",
]
