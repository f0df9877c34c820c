"""The wire codec: exact round trips of the whitelisted dtypes and refusal of everything else."""

from __future__ import annotations

import base64
import json
import threading

import msgpack
import numpy as np
import pytest

from rnrdp_client import wire
from rnrdp_client.wire import WireError

DTYPES = ["?", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8"]


@pytest.mark.parametrize("dt", DTYPES)
@pytest.mark.parametrize("shape", [(), (0,), (7,), (2, 3), (1, 2, 3, 1)])
def test_round_trip(dt, shape):
    a = np.asarray(np.arange(int(np.prod(shape)), dtype=np.float64).reshape(shape) * 1.5 - 3).astype(dt)
    b = wire.decode(wire.encode({"a": a, "nested": [{"x": a}]}))
    for got in (b["a"], b["nested"][0]["x"]):
        assert got.dtype == np.dtype(dt).newbyteorder("<") and got.shape == shape
        np.testing.assert_array_equal(got, a)


def test_encoding_is_the_documented_map():
    a = np.array([1.0, -2.0], np.float32)
    m = msgpack.unpackb(wire.encode({"obs": a}), raw=False)
    assert m == {"obs": {"__ndarray__": True, "dtype": "<f4", "shape": [2], "data": a.tobytes()}}


def test_big_endian_and_non_contiguous_are_normalised():
    a = np.arange(12, dtype=">f8").reshape(3, 4)[:, ::2]
    m = msgpack.unpackb(wire.encode(a), raw=False)
    assert m["dtype"] == "<f8" and m["shape"] == [3, 2]
    np.testing.assert_array_equal(wire.decode(wire.encode(a)), a)


def test_numpy_scalars_become_numbers():
    assert wire.decode(wire.encode({"x": np.float32(1.5), "n": np.int64(3), "b": np.bool_(True)})) == {"x": 1.5, "n": 3, "b": True}


@pytest.mark.parametrize(
    "arr",
    [np.array(["a"]), np.array([1 + 2j]), np.array([None], dtype=object), np.zeros(2, dtype=[("x", "f4")]),
     np.array(["2020-01-01"], dtype="datetime64[D]"), np.zeros(2, dtype=np.longdouble)],
    ids=["str", "complex", "object", "structured", "datetime", "longdouble"],
)
def test_encoder_refuses_non_numeric(arr):
    if arr.dtype == np.float64:  # longdouble is float64 on some platforms
        pytest.skip("longdouble is float64 here")
    with pytest.raises(WireError, match="not allowed"):
        wire.encode({"a": arr})


def test_encoder_refuses_arbitrary_objects():
    class X:
        pass

    with pytest.raises(WireError, match="no pickle"):
        wire.encode({"x": X()})


def _nd(**over):
    m = {"__ndarray__": True, "dtype": "<f4", "shape": [2], "data": b"\0" * 8}
    m.update(over)
    return msgpack.packb({"a": m}, use_bin_type=True)


@pytest.mark.parametrize(
    "body,match",
    [
        (_nd(dtype="|O"), "not allowed"),
        (_nd(dtype=">f4"), "not allowed"),
        (_nd(dtype="<c8"), "not allowed"),
        (_nd(dtype="<U1"), "not allowed"),
        (_nd(dtype=3), "not allowed"),
        (_nd(shape=[3]), "needs 12"),
        (_nd(shape=[-2]), "ints >= 0"),
        (_nd(shape=[2.0]), "ints >= 0"),
        (_nd(shape=[True, True]), "ints >= 0"),
        (_nd(shape="2"), "shape"),
        (_nd(shape=[1] * 33), "at most 32"),
        (_nd(data="xxxxxxxx"), "bytes"),
        (_nd(extra=1), "exactly the keys"),
        (msgpack.packb({"a": {"__ndarray__": True, "dtype": "<f4", "shape": [0]}}), "missing data"),
        (_nd(__ndarray__=1), "true"),
        (msgpack.packb(msgpack.ExtType(1, b"x")), "ext type"),
        (b"\xc1", "not a valid msgpack"),
        (b"\x92\x01", "not a valid msgpack"),
        (msgpack.packb(1) + msgpack.packb(2), "more than one"),
        (b"", "empty"),
    ],
)
def test_decoder_refuses(body, match):
    with pytest.raises(WireError, match=match):
        wire.decode(body)


def test_decoder_aliases_and_readonly_views():
    m = msgpack.packb({"__ndarray__": True, "dtype": "float32", "shape": [2], "data": np.ones(2, np.float32).tobytes()})
    a = wire.decode(m)
    assert a.dtype == np.float32 and not a.flags.writeable
    m = msgpack.packb({"__ndarray__": True, "dtype": "<u1", "shape": [1], "data": b"\x07"})
    assert wire.decode(m).tolist() == [7]


def test_deep_nesting_is_an_error_not_a_crash():
    deep = b"\x91" * 100_000 + b"\x00"
    with pytest.raises(WireError):
        wire.decode(deep)


def test_json_side():
    a = np.array([[1, 2], [3, 4]], np.int16)
    assert json.loads(wire.encode_json({"a": a, "f": np.float32(0.5)})) == {"a": [[1, 2], [3, 4]], "f": 0.5}
    b64 = {"__ndarray__": True, "dtype": "<i2", "shape": [2, 2], "data": base64.b64encode(a.tobytes()).decode()}
    np.testing.assert_array_equal(wire.decode_json(json.dumps({"x": b64}).encode())["x"], a)
    with pytest.raises(WireError, match="base64"):
        wire.decode_json(json.dumps({"x": {**b64, "data": "!!!"}}).encode())
    with pytest.raises(WireError, match="NaN"):
        wire.decode_json(b'{"x": NaN}')
    with pytest.raises(WireError, match="not valid JSON"):
        wire.decode_json(b"{")
    with pytest.raises(WireError):
        wire.encode_json({"a": np.array(["s"])})


def test_nesting_limit_counts_levels_and_never_recurses():
    def nest(depth):  # depth levels: the outer map, then lists
        inner = []
        for _ in range(depth - 2):
            inner = [inner]
        return {"a": inner}

    for codec, dec in ((wire.encode, wire.decode), (wire.encode_json, wire.decode_json)):
        assert dec(codec(nest(wire.MAX_DEPTH))) == nest(wire.MAX_DEPTH)
        with pytest.raises(wire.NestingError, match=f"33 levels deep; at most {wire.MAX_DEPTH}"):
            dec(codec(nest(33)))
    # deeper than msgpack's C parser and than Python's recursion limit: the same error
    with pytest.raises(wire.NestingError):
        wire.decode(b"\x91" * 100_000 + b"\x90")
    with pytest.raises(wire.NestingError):
        wire.decode_json(b"[" * 100_000 + b"]" * 100_000)
    wire.check_depth([[0] * 1000] * 100)  # wide is fine
    assert issubclass(wire.NestingError, wire.WireError)


def test_a_failed_encode_leaves_nothing_behind_for_the_next():
    """The encoder keeps one msgpack Packer per thread: a message refused halfway must not
    leave its first bytes in front of the next message."""
    ok = {"a": np.arange(3, dtype=np.float32), "b": "x"}
    for bad in ({"a": [1, 2, object()]}, {"a": np.zeros(2, np.float32), "b": 2**70}, {"a": np.array(["s"])}):
        with pytest.raises(WireError):
            wire.encode(bad)
        assert wire.encode(ok) == msgpack.packb({"a": wire.pack_ndarray(ok["a"]), "b": "x"}, use_bin_type=True)


def test_threads_encode_at_once_without_mixing_messages():
    def work(i, out):
        for k in range(500):
            msg = {"i": i, "k": k, "a": np.full(17, i, np.float32)}
            back = wire.decode(wire.encode(msg))
            if back["i"] != i or back["k"] != k or not (back["a"] == i).all():
                out.append((i, k))
                return

    bad: list = []
    ts = [threading.Thread(target=work, args=(i, bad)) for i in range(6)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not bad
