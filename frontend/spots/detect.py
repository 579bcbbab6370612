"""The spot detector's entry: every stage in order on one pre-processed frame.

Each stage reads the frame through one `FrameContext` (images, config, scale,
asphalt level, the lot's measured line width).
"""

from __future__ import annotations

import math

import numpy as np

from skygraph.frontend.preprocess import Preprocessed
from skygraph.frontend.spots.assemble import assemble_spots
from skygraph.frontend.spots.config import SpotDetectorConfig
from skygraph.frontend.spots.context import FrameContext
from skygraph.frontend.spots.detections import SpotDetections
from skygraph.frontend.spots.entrance_lines import find_entrance_lines
from skygraph.frontend.spots.free_ends import free_separators
from skygraph.frontend.spots.lines import find_segments, join_edges, oriented_edges
from skygraph.frontend.spots.roots import add_roots
from skygraph.frontend.spots.rows import choose_row_separators
from skygraph.frontend.spots.separators import attach_separators
from skygraph.frontend.spots.stripes import consistent_width, pair_stripes


def detect_spots(ground: Preprocessed, config: SpotDetectorConfig = SpotDetectorConfig()) -> SpotDetections:
    """Every spot whose corners can be seen in a pre-processed working image (see the package docstring)."""
    frame = FrameContext.of(ground, config)
    segments = find_segments(frame)
    edges, lot = oriented_edges(frame, segments)
    frame = frame.with_lot(lot)
    lines = join_edges(frame, edges)
    stripes = consistent_width(frame, pair_stripes(frame, lines))
    widths = [st.width_px for st in stripes if st.b.support_px > 0]
    if widths:
        frame = frame.with_line_width(float(np.median(widths)))
    attachments = add_roots(frame, choose_row_separators(frame, attach_separators(frame, stripes)))
    free = free_separators(frame, stripes, attachments)
    twins = [a.twin for a in attachments if a.twin is not None]
    find_entrance_lines(frame, stripes, attachments + twins + [a for a, _ in free])
    spots = assemble_spots(frame, attachments, free)
    return SpotDetections(tuple(spots), len(segments), len(lines), len(stripes), len(attachments) + len(free),
                          None if lot is None else math.degrees(lot.directions_rad[0]),
                          tuple(np.array(s.ends()) for s in stripes))
