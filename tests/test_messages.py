"""Codec: round trips and every rejection path of decode."""

import msgpack
import numpy as np
import pytest

from sbip.messages import MessageError, decode, encode, load_schema, make_header


def state(**over):
    msg = {
        "header": make_header("robot_state", 5_000_000, 1),
        "robot": "anymal_c",
        "q": np.zeros(19),
        "v": np.zeros(18),
        "imu_angular_velocity": np.zeros(3),
        "imu_linear_acceleration": np.array([0.0, 0.0, 9.81]),
        "imu_orientation": np.array([0.0, 0.0, 0.0, 1.0]),
        "tau_measured": np.zeros(12),
    }
    msg.update(over)
    return msg


def test_round_trip_keeps_arrays_and_header():
    msg = state(q=np.arange(19.0))
    out = decode("robot_state", encode("robot_state", msg))
    np.testing.assert_array_equal(out["q"], np.arange(19.0))
    assert out["q"].dtype == np.float64
    assert out["header"]["stamp"] == 5_000_000 and out["header"]["seq"] == 1
    assert out["header"]["version"] == load_schema("robot_state").version


def test_optional_fields_may_be_absent_or_null():
    cmd = {"header": make_header("robot_command", 0, 0), "tau": np.ones(12), "kp": None}
    out = decode("robot_command", encode("robot_command", cmd))
    assert out["kp"] is None and "q_des" not in out


def raw(msg):
    """Pack without validation, to build bad payloads."""

    def default(o):
        if isinstance(o, np.ndarray):
            return {"dtype": o.dtype.str, "shape": list(o.shape), "data": o.tobytes()}
        raise TypeError

    return msgpack.packb(msg, default=default, use_bin_type=True)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1\xff garbage", "not valid msgpack"),
        (msgpack.packb([1, 2, 3]), "not a map"),
        (raw({k: v for k, v in state().items() if k != "header"}), "header"),
        (raw(state(header={**make_header("robot_state", 0, 0), "version": 99})), "version"),
        (raw(state(header=make_header("cmd_vel", 0, 0))), "type"),
        (raw({k: v for k, v in state().items() if k != "q"}), "missing"),
        (raw(state(extra=1.0)), "unknown field"),
        (raw(state(q=np.zeros(19, dtype=np.float32))), "dtype"),
        (raw(state(imu_orientation=np.zeros(5))), "axis 0 has size 5"),
        (raw(state(q=np.full(19, np.nan))), "NaN"),
        (raw(state(v=np.array([np.inf] * 18))), "NaN or infinite"),
        (raw(state(q=[0.0] * 19)), "typed array"),
        (raw(state(robot=3)), "string"),
    ],
)
def test_decode_rejects_with_reason(payload, reason):
    with pytest.raises(MessageError, match=reason):
        decode("robot_state", payload)


def test_named_dimensions_must_agree():
    # nf = 4 in foot_positions but 3 in contact: inconsistent within one message.
    truth = {
        "header": make_header("terrain_estimate", 0, 0),
        "plane": np.zeros(3),
        "normal": np.array([0, 0, 1.0]),
        "filtered_points": np.zeros((4, 3)),
        "penetration": np.zeros(3),
        "delta_avg": 0.0,
        "contact": np.ones(4, bool),
        "kp_est": 1.0,
        "kd_est": 1.0,
        "kp_std": 1.0,
        "kd_std": 1.0,
    }
    with pytest.raises(MessageError, match="dimension 'nf'"):
        encode("terrain_estimate", truth)


def test_truncated_array_bytes_rejected():
    msg = state()
    packed = msgpack.unpackb(encode("robot_state", msg), raw=False)
    packed["q"]["data"] = packed["q"]["data"][:-8]
    with pytest.raises(MessageError, match="do not fill shape"):
        decode("robot_state", msgpack.packb(packed, use_bin_type=True))


def test_encode_refuses_nan_so_nothing_bad_is_sent():
    with pytest.raises(MessageError, match="NaN"):
        encode(
            "robot_command",
            {"header": make_header("robot_command", 0, 0), "tau": np.array([np.nan] * 12)},
        )


def test_unknown_type_lists_known():
    with pytest.raises(MessageError, match="known"):
        load_schema("nope")
