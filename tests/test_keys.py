"""GTSAM keys: one symbol per family, (target, frame, corner) packed in one place."""

import gtsam
import pytest

from skygraph.estimation import keys


@pytest.mark.parametrize("target", [0, 1, 7, keys.MAX_TARGETS - 1])
@pytest.mark.parametrize("frame", [0, 1, 29_999, keys.MAX_FRAME])
def test_target_keys_round_trip(target, frame):
    for corner in range(keys.CORNERS):
        assert keys.unpack_target_key(keys.target_corner_key(target, frame, corner))[1:] == (target, frame, corner)
    assert keys.unpack_target_key(keys.target_pose_key(target, frame))[1:] == (target, frame, 0)
    assert keys.unpack_target_key(keys.target_velocity_key(target, frame))[1:] == (target, frame, 0)


def test_key_families_never_collide():
    made = set()
    families = [
        [keys.camera_key(f) for f in range(50)],
        [keys.feature_key(m) for m in range(10)],
        [keys.feature_corner_key(m, k) for m in range(10) for k in range(4)],
        [keys.target_pose_key(t, f) for t in range(3) for f in range(50)],
        [keys.target_velocity_key(t, f) for t in range(3) for f in range(50)],
        [keys.target_corner_key(t, f, k) for t in range(3) for f in range(50) for k in range(4)],
        [keys.calibration_key()],
    ]
    for family in families:
        assert len(set(family)) == len(family)
        assert not made & set(family)
        made |= set(family)


def test_symbols_read_as_their_family():
    assert gtsam.DefaultKeyFormatter(keys.camera_key(12)) == "x12"
    assert gtsam.DefaultKeyFormatter(keys.feature_key(3)) == "l3"
    assert keys.unpack_target_key(keys.target_pose_key(2, 5))[0] == "e"


@pytest.mark.parametrize(
    "make",
    [
        lambda: keys.camera_key(-1),
        lambda: keys.target_pose_key(0, keys.MAX_FRAME + 1),
        lambda: keys.target_pose_key(keys.MAX_TARGETS, 0),
        lambda: keys.target_corner_key(0, 0, 4),
        lambda: keys.unpack_target_key(keys.camera_key(3)),
    ],
)
def test_out_of_range_keys_are_refused(make):
    with pytest.raises(ValueError):
        make()
