"""Codec: round trips and every rejection path of decode."""

from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sbip.recording.mcap_io import read_messages
from sbip.runtime.messages import (
    MessageError,
    _from_struct,
    _typed_decoder,
    decode,
    decode_reference,
    encode,
    load_schema,
    make_header,
    type_for_key,
)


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


def _dims_payload(nq, nv, nj):
    return raw(state(q=np.zeros(nq), v=np.zeros(nv), tau_measured=np.zeros(nj)))


def test_a_cached_layout_still_checks_every_message():
    good = encode("robot_state", state(q=np.arange(19.0)))
    decode("robot_state", good)  # the layout of these shapes is now cached
    typed = _typed_decoder("robot_state")
    assert typed.layout[0] is not None and typed.layout[0].lengths[0] == 19 * 8
    # Same shapes as the cached layout: bytes, finiteness and the caller's dims still count.
    packed = msgpack.unpackb(good, raw=False)
    packed["tau_measured"]["data"] = packed["tau_measured"]["data"][:-8]
    with pytest.raises(MessageError, match="do not fill shape"):
        decode("robot_state", msgpack.packb(packed, use_bin_type=True))
    with pytest.raises(MessageError, match="NaN"):
        decode("robot_state", raw(state(imu_orientation=np.array([0, 0, np.inf, 1.0]))))
    with pytest.raises(MessageError, match="nq"):
        decode("robot_state", good, dims={"nq": 20})
    assert decode("robot_state", good, dims={"nq": 19})["q"][18] == 18.0
    # Other sizes of the named dimensions make their own layout; a wrong fixed size does not.
    small = decode("robot_state", _dims_payload(7, 6, 3))
    assert small["q"].shape == (7,) and small["tau_measured"].shape == (3,)
    with pytest.raises(MessageError, match="axis 0 has size 3"):
        decode("robot_state", raw(state(imu_orientation=np.ones(3))))
    out = decode("robot_state", good)
    np.testing.assert_array_equal(out["q"], np.arange(19.0))
    assert out["imu_orientation"].tolist() == [0.0, 0.0, 0.0, 1.0]


def test_arrays_of_a_decode_are_views_of_one_buffer_in_field_order():
    out = decode("robot_state", encode("robot_state", state(q=np.arange(19.0), v=np.ones(18))))
    assert out["q"].base is out["v"].base is not None
    assert out["v"].tolist() == [1.0] * 18 and out["tau_measured"].tolist() == [0.0] * 12


def test_encoder_gives_msgpacks_bytes_for_numpy_scalars_and_strided_arrays():
    def default(o):
        if isinstance(o, np.ndarray):
            o = np.ascontiguousarray(o)
            return {"dtype": o.dtype.str, "shape": list(o.shape), "data": o.tobytes()}
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError

    header = {**make_header("robot_state", 7, 2), "stamp": np.int64(7)}
    msg = state(
        header=header,
        q=np.arange(38.0)[::2],  # strided
        v=np.asfortranarray(np.arange(18.0)),
        imu_angular_velocity=np.array([np.float64(1.5), 2, 3]),
    )
    reference = msgpack.packb(msg, default=default, use_bin_type=True)
    assert encode("robot_state", msg, trusted=True) == reference
    checked = {**msg, "header": make_header("robot_state", 7, 2)}  # validation wants ints
    assert encode("robot_state", checked) == msgpack.packb(
        checked, default=default, use_bin_type=True
    )
    cmd = {"header": make_header("cmd_vel", 0, 0), "vx": 1, "vy": np.float64(0.5), "yaw_rate": 0}
    packed = encode("cmd_vel", cmd, trusted=True)
    assert msgpack.unpackb(packed) == {**cmd, "vx": 1.0, "vy": 0.5, "yaw_rate": 0.0}
    assert type(msgpack.unpackb(packed)["vx"]) is float  # the schema's number, not an int


def test_encode_refuses_nan_so_nothing_bad_is_sent():
    with pytest.raises(MessageError, match="NaN"):
        encode(
            "robot_command",
            {"header": make_header("robot_command", 0, 0), "tau": np.array([np.nan] * 12)},
        )


def test_unknown_type_lists_known():
    with pytest.raises(MessageError, match="known"):
        load_schema("nope")


# ---- fast paths against the reference ---------------------------------------------------

GOLDEN = sorted((Path(__file__).parent / "golden").glob("*.mcap"))


def _golden_messages(per_key: int = 40):
    """Up to ``per_key`` recorded payloads of every key of every golden recording."""
    out = []
    for path in GOLDEN:
        seen: dict[str, int] = {}
        for rec in read_messages(path):
            if seen.get(rec.key, 0) < per_key:
                seen[rec.key] = seen.get(rec.key, 0) + 1
                out.append((rec.key, rec.payload))
    return out


def _same(a, b):
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], np.ndarray):
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape
            np.testing.assert_array_equal(a[key], b[key])
        else:
            assert a[key] == b[key] and type(a[key]) is type(b[key]), key


def test_golden_messages_decode_and_reencode_byte_for_byte():
    messages = _golden_messages()
    assert len({k for k, _ in messages}) >= 7  # every stack key, status included
    for key, payload in messages:
        msg_type = type_for_key(key)
        fast, ref = decode(msg_type, payload), decode_reference(msg_type, payload)
        _same(fast, ref)
        typed = _typed_decoder(msg_type)
        if msg_type != "status":  # status has free-form maps: reference path only
            # A valid message takes the typed path (a broken one would fall back silently).
            assert _from_struct(typed, typed.decoder.decode(payload), None) is not None, key
        # The cached-framing encoder gives msgpack's bytes, validated or trusted.
        assert encode(msg_type, ref) == payload, key
        assert encode(msg_type, ref, trusted=True) == payload, key


def _outcome(fn, msg_type, payload):
    try:
        return ("ok", fn(msg_type, payload))
    except MessageError as exc:
        return ("rejected", str(exc))


_SAMPLES = None


def _samples():
    global _SAMPLES
    if _SAMPLES is None:
        _SAMPLES = [
            (type_for_key(k), msgpack.unpackb(p, raw=False)) for k, p in _golden_messages(3)
        ]
    return _SAMPLES


_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**64), max_value=2**64),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.binary(max_size=64),
    st.sampled_from(["<f8", "|b1", "|O", "<f4", "float64", "V8", "<i8"]),
)
_value = st.recursive(
    _leaf,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)


def _mutate(data, obj):
    """A random structural mutation of a decoded message (nested maps and lists)."""
    path = []
    node = obj
    while isinstance(node, (dict, list)) and node and data.draw(st.booleans()):
        key = data.draw(
            st.sampled_from(sorted(node, key=str) if isinstance(node, dict) else range(len(node)))
        )
        path.append((node, key))
        node = node[key]
    if not path:
        return data.draw(_value)
    parent, key = path[-1]
    action = data.draw(st.sampled_from(["replace", "delete", "add"]))
    if action == "delete":
        del parent[key]
    elif action == "add" and isinstance(parent, dict):
        parent[data.draw(st.text(max_size=6))] = data.draw(_value)
    else:
        parent[key] = data.draw(_value)
    return obj


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_fuzz_decode_raises_only_message_error_and_agrees_with_reference(data):
    import copy

    msg_type, sample = data.draw(st.sampled_from(_samples()))
    kind = data.draw(st.sampled_from(["mutate", "bytes", "truncate"]))
    if kind == "bytes":
        payload = data.draw(st.binary(max_size=256))
    else:
        mutated = _mutate(data, copy.deepcopy(sample))
        try:
            payload = msgpack.packb(mutated, use_bin_type=True)
        except (TypeError, ValueError, OverflowError):
            return  # not representable in msgpack at all
        if kind == "truncate" and payload:
            payload = payload[: data.draw(st.integers(0, len(payload) - 1))]
    fast = _outcome(decode, msg_type, payload)
    ref = _outcome(decode_reference, msg_type, payload)
    assert fast[0] == ref[0], (fast, ref)
    if fast[0] == "ok":
        _same(fast[1], ref[1])
    else:
        assert fast[1] == ref[1]


@pytest.mark.parametrize("msg_type", ["robot_state", "plan", "robot_command"])
def test_oversize_payload_refused_before_unpacking(msg_type):
    cap = load_schema(msg_type).max_bytes
    with pytest.raises(MessageError, match="exceeds the limit"):
        decode(msg_type, b"\x00" * (cap + 1))


@pytest.mark.parametrize(
    "header, reason",
    [
        ({"stamp": -1}, "outside"),
        ({"stamp": 2**63}, "outside"),
        ({"stamp": 1.0e30}, "must be an integer"),
        ({"input_stamp": 2**64 - 1}, "outside"),
        ({"seq": -5}, "outside"),
        ({"extra": 1}, "unknown field"),
    ],
)
def test_impossible_stamps_rejected(header, reason):
    msg = state()
    msg["header"] = {**msg["header"], **header}
    with pytest.raises(MessageError, match=reason):
        decode("robot_state", raw(msg))


def test_object_dtype_is_a_counted_rejection_not_a_crash():
    packed = msgpack.unpackb(encode("robot_state", state()), raw=False)
    packed["q"]["dtype"] = "|O"
    with pytest.raises(MessageError, match="dtype"):
        decode("robot_state", msgpack.packb(packed, use_bin_type=True))
