"""scripts/survey_draws.py's pieces: the survey floor it reports, and its draws."""

from __future__ import annotations

import importlib.util
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from skygraph.frontend.types import FeatureMarker, Site, Target

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "survey_draws.py"


@pytest.fixture(scope="module")
def sd():
    spec = importlib.util.spec_from_file_location("survey_draws", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _site() -> Site:
    markers = tuple(FeatureMarker(10 + k, np.array([5.0 * k, 4.0 * (-1) ** k, 0.0]), 0.05) for k in range(6))
    return Site("DICT_6X6_250", 0.5, markers, (Target("roller1", 1, 1.1, 0.5, "roller"),))


def test_the_floor_is_zero_for_a_perfect_survey_and_the_offset_for_a_shifted_one(sd):
    true = _site()
    target = np.array([[12.0, 1.0, 1.1], [14.0, -2.0, 1.1]])
    seen = {m.marker_id for m in true.feature_markers}
    assert np.allclose(sd.common_offset_bound(true, true, seen, target), 0.0, atol=1e-12)
    shift = np.array([0.03, -0.04, 0.0])
    shifted = replace(true, feature_markers=tuple(replace(m, site_t_marker=m.site_t_marker + shift)
                                                  for m in true.feature_markers))
    assert np.allclose(sd.common_offset_bound(shifted, true, seen, target), 0.05, atol=1e-9)


def test_draws_scatter_each_marker_by_its_own_sigma(sd):
    true = _site()
    rng = np.random.default_rng(3)
    errors = np.array([[m.site_t_marker - t.site_t_marker for m, t in
                        zip(sd.drawn_site(true, rng).feature_markers, true.feature_markers)] for _ in range(400)])
    assert errors.reshape(-1, 3).std(axis=0) == pytest.approx([0.05] * 3, rel=0.08)
