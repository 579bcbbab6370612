"""Parking spots in one pre-processed frame: their inner corners, sub-pixel.

    found = detect_spots(ground, SpotDetectorConfig())   # ground: skygraph.frontend.preprocess.Preprocessed
    for spot in found.spots: spot.corner_index, spot.corners_px   # working pixels

The thesis's chain, with its contour stage replaced where worn paint breaks it:

1. Line segments: OpenCV's FastLineDetector on the enhanced image. Each
   segment is an edge of paint; the side the paint is on is read from the
   smooth image (and too faint an edge is dropped).
2. The lot's orientation: the dominant segment direction modulo 90 degrees;
   segments along it or across it are kept, the rest (car bodies, grain) go.
3. Collinear segments are joined into edge lines across gaps: broken or faded
   paint up to `max_gap_m`, any gap mostly hidden by the masked car.
4. Painted lines: pairs of antiparallel edge lines a line's width apart with
   paint between them (stripes), checked against the thresholded image.
5. The rectangle filter in metres (the scale from the roof marker): a
   separator is a stripe that ends on a perpendicular back line's inner edge
   (within `junction_gap_m`: a faint last piece), or whose free end lies one
   spot depth from it; one per half spot width along a back line, and a back
   line must have a separator that reaches it (a kerb has none); a spot lies between
   separators one spot width apart along a back line, or beside a lone
   separator where the back line runs on (its other side out of view, worn or
   hidden). The thesis found closed quadrilaterals by contours and polygon
   approximation of the thresholded image; a spot's open entrance and every
   break in worn paint split those contours, so here the rectangle is built
   from the joined lines and tested by its size in metres the same way.
   A row whose back line is out of view (or under parked cars) still shows its
   separators' free ends: a stripe of the separators' direction whose end lies
   on asphalt, on the line through two other separators' ends (or beside one a
   spot width over), gives its entrance corners without a back line.
   A separator a parked car stands over shows at most its root at the back
   line or its last piece at the entrance line: where the row's lattice of
   spot widths (fitted to the separators seen at the back line) puts one, paint
   a line wide leaving the back line, or ending on the row's entrance line with
   asphalt past it, gives those corners (one edge seen is enough beside a car,
   the other a line width over).
6. Inner corners: a back corner where a separator's inner edge meets the back
   line's inner edge, an entrance corner where the separator's inner edge
   ends. Edges are refined to sub-pixel by fitting a line to the gradient
   peaks across the edge (parabola on the steepest sample), counting only
   samples where paint meets asphalt or the paint is a whole line wide (a
   parked car's body over part of a line shows the car's edge there); an edge
   hidden that way is taken as its line's other edge one line width over (the
   lot's line width: the median of the frame's lines). The separator's end is
   where the intensity inside the paint falls through the halfway level for
   good; a row's entrances lie on one line (straight in the image, not at one
   pixel depth from the back line: perspective), so an end short of it is worn
   paint, and that separator's entrance corners are where its inner edges cross
   the line (worn-through paint bridged). A corner is reported only where its lines are
   seen up to it: a corner at the image border, under the car or past a worn
   end is left out, and the spot keeps its other corners.

Corner numbering (skygraph.frontend.types.SpotObservation): 0 entrance-left,
1 entrance-right, 2 back-right, 3 back-left, as a driver entering the spot
sees them. The working image is a nadir view whose (u, v) pixels show the
ground mirrored (v runs down), so the driver's left of an image direction
(du, dv) is (dv, -du).
"""

from skygraph.frontend.spots.config import (
    AssemblyConfig, CornerConfig, EdgeFitConfig, EndConfig, FreeEndConfig, LineConfig, LineFitConfig, PieceConfig,
    RootConfig, RowConfig, SeparatorConfig, SpotDetectorConfig, SpotGeometry, StripeConfig,
)
from skygraph.frontend.spots.detect import detect_spots
from skygraph.frontend.spots.detections import DetectedSpot, SpotDetections

__all__ = [
    "AssemblyConfig", "CornerConfig", "DetectedSpot", "EdgeFitConfig", "EndConfig", "FreeEndConfig", "LineConfig",
    "LineFitConfig", "PieceConfig", "RootConfig", "RowConfig", "SeparatorConfig", "SpotDetections",
    "SpotDetectorConfig", "SpotGeometry", "StripeConfig", "detect_spots",
]
