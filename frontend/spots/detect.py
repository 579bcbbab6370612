"""The spot detector's entry: every stage in order on one pre-processed frame."""

from __future__ import annotations

import math

import numpy as np

from skygraph.frontend.preprocess import Preprocessed
from skygraph.frontend.spots.config import SpotDetectorConfig
from skygraph.frontend.spots.detections import SpotDetections
from skygraph.frontend.spots.context import asphalt_level
from skygraph.frontend.spots.lines import find_segments, join_edges, oriented_edges
from skygraph.frontend.spots.stripes import consistent_width, pair_stripes
from skygraph.frontend.spots.separators import attach_separators
from skygraph.frontend.spots.free_ends import free_separators
from skygraph.frontend.spots.roots import add_roots
from skygraph.frontend.spots.assemble import assemble_spots


def detect_spots(ground: Preprocessed, config: SpotDetectorConfig = SpotDetectorConfig()) -> SpotDetections:
    """Every spot whose corners can be seen in a pre-processed working image (see the module docstring)."""
    px = 1.0 / ground.gsd_m  # working pixels per metre
    segments = find_segments(ground, config, px)
    edges, angle = oriented_edges(ground, segments, config, px)
    lines = join_edges(ground, edges, config, px)
    stripes = consistent_width(pair_stripes(ground, lines, config, px))
    widths = [st.width_px for st in stripes if st.b.support_px > 0]
    line_px = float(np.median(widths)) if widths else config.geometry.line_width_m * px
    asphalt = asphalt_level(ground)  # a median over the frame: once, for every stage
    attachments = add_roots(ground, attach_separators(ground, stripes, config, px, asphalt), config, px, line_px, asphalt)
    free = free_separators(ground, stripes, attachments, config, px, asphalt)
    spots = assemble_spots(ground, attachments, free, config, px, line_px, asphalt)
    return SpotDetections(tuple(spots), len(segments), len(lines), len(stripes), len(attachments) + len(free),
                          None if angle is None else math.degrees(angle),
                          tuple(np.array(s.ends()) for s in stripes))
