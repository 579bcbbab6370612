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
        [keys.ground_point_key(h, j) for h in range(3) for j in range(30)],
        [keys.camera_gps_bias_key(k) for k in range(50)],
        [keys.spot_corner_key(i, k) for i in range(10) for k in range(4)],
    ]
    for family in families:
        assert len(set(family)) == len(family)
        assert not made & set(family)
        made |= set(family)


def test_symbols_read_as_their_family():
    assert gtsam.DefaultKeyFormatter(keys.camera_key(12)) == "x12"
    assert gtsam.DefaultKeyFormatter(keys.feature_key(3)) == "l3"
    assert keys.unpack_target_key(keys.target_pose_key(2, 5))[0] == keys.TARGET_POSE


@pytest.mark.parametrize("index", [0, 1, 37, 29_999])
def test_every_key_is_read_back_as_what_made_it(index):
    """kind_of names each family, and each decoder inverts its maker."""
    k = index % keys.CORNERS
    made = [
        (keys.camera_key(index), keys.CAMERA, keys.camera_frame, index),
        (keys.feature_key(index), keys.FEATURE, keys.feature_index, index),
        (keys.feature_corner_key(index, k), keys.FEATURE_CORNER, keys.feature_corner, (index, k)),
        (keys.target_pose_key(3, index), keys.TARGET_POSE, keys.unpack_target_key, (keys.TARGET_POSE, 3, index, 0)),
        (keys.target_velocity_key(3, index), keys.TARGET_VELOCITY, keys.unpack_target_key,
         (keys.TARGET_VELOCITY, 3, index, 0)),
        (keys.target_corner_key(3, index, k), keys.TARGET_CORNER, keys.unpack_target_key,
         (keys.TARGET_CORNER, 3, index, k)),
        (keys.ground_point_key(index, 7), keys.GROUND_POINT, keys.unpack_ground_key, (index, 7)),
        (keys.camera_gps_bias_key(index), keys.CAMERA_GPS_BIAS, keys.camera_gps_bias_index, index),
        (keys.spot_corner_key(index, k), keys.SPOT_CORNER, keys.spot_corner, (index, k)),
    ]
    for key, kind, decode, packed in made:
        assert keys.kind_of(key) == kind
        assert decode(key) == packed
    assert keys.kind_of(keys.calibration_key()) == keys.CALIBRATION
    assert keys.kind_of(gtsam.symbol("z", index)) is None


@pytest.mark.parametrize("decode", [keys.camera_frame, keys.feature_index, keys.feature_corner,
                                    keys.camera_gps_bias_index, keys.spot_corner, keys.unpack_ground_key])
def test_a_decoder_refuses_another_familys_key(decode):
    with pytest.raises(ValueError, match="expected"):
        decode(keys.calibration_key())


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
