"""The rnrdp wire format: msgpack messages with explicitly encoded ndarrays.

Shared by the server (:mod:`rnrdp_server`) and the client (:mod:`rnrdp_client`); it needs
numpy and msgpack only.  No pickle is used anywhere, ever.

Specification
=============

Message
    Every request and reply body is exactly one msgpack object, normally a map with
    string keys.  Strings are msgpack ``str`` (UTF-8), byte strings are msgpack ``bin``
    (the msgpack 2.0 "use_bin_type" convention).  msgpack *ext* types are not used and a
    decoder refuses them.  Map keys must be strings or integers.

ndarray
    An n-dimensional array is a map with exactly these four keys::

        {"__ndarray__": true,
         "dtype": "<f4",          # str, see the whitelist below
         "shape": [39],           # array of ints >= 0; [] is a 0-d array
         "data": <bin 156>}       # the raw element bytes, C (row-major) order

    * ``dtype`` is one of the whitelisted numeric types, always little-endian, written
      as numpy's ``dtype.str``:

      ======== ========================================
      dtype    meaning
      ======== ========================================
      ``|b1``  bool (one byte, 0 or 1)
      ``|i1``  int8            ``|u1``  uint8
      ``<i2``  int16           ``<u2``  uint16
      ``<i4``  int32           ``<u4``  uint32
      ``<i8``  int64           ``<u8``  uint64
      ``<f2``  float16 (IEEE half)
      ``<f4``  float32
      ``<f8``  float64
      ======== ========================================

      A decoder also accepts ``<`` in place of ``|`` for the one-byte types and the
      numpy names (``"float32"``, ``"uint8"``, ``"bool"``, ...).  Anything else is
      refused: big-endian (``>f4``), object (``|O``), strings, complex, datetimes,
      structured dtypes.
    * ``shape`` has at most 32 dimensions.
    * ``len(data)`` must equal ``prod(shape) * itemsize`` exactly.
    * An encoder writes C-contiguous little-endian bytes (it converts big-endian or
      non-contiguous arrays first) and refuses non-whitelisted dtypes.
    * A map that has the key ``"__ndarray__"`` but breaks any of these rules is an
      error, never passed through as a plain map.

    numpy scalars (``np.float32(1.5)``) are written as plain msgpack numbers.  A decoded
    ndarray is a read-only numpy view on the message bytes (copy it to modify it).

JSON
    The HTTP API also speaks JSON (``Content-Type: application/json``) so that curl
    works.  In JSON an array is a (nested) list of numbers.  A JSON request may also
    use the ndarray map above with ``data`` as a base64 string.  JSON replies carry
    arrays as nested lists (floats as JSON numbers).

Nesting
    Maps and arrays nest at most :data:`MAX_DEPTH` (32) levels deep, the message itself
    being level 1 (a decoded ndarray counts as a leaf).  A deeper message is refused with
    :class:`NestingError` before anything walks it recursively.

Errors
    :func:`decode` raises :class:`WireError` (a ``ValueError``) naming the problem for
    any body that is not a valid message.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import threading
from typing import Any

import msgpack
import numpy as np

__all__ = [
    "WireError",
    "NestingError",
    "MAX_DEPTH",
    "MSGPACK",
    "JSON",
    "NDARRAY_KEY",
    "ALLOWED_DTYPES",
    "encode",
    "decode",
    "encode_json",
    "decode_json",
    "pack_ndarray",
    "unpack_ndarray",
    "to_jsonable",
]

MSGPACK = "application/msgpack"
JSON = "application/json"
NDARRAY_KEY = "__ndarray__"
MAX_NDIM = 32
MAX_DEPTH = 32

# Canonical little-endian dtype strings (numpy's dtype.str) of the whitelist.
ALLOWED_DTYPES: dict[str, np.dtype] = {
    np.dtype(t).newbyteorder("<").str: np.dtype(t).newbyteorder("<")
    for t in (
        np.bool_,
        np.int8,
        np.int16,
        np.int32,
        np.int64,
        np.uint8,
        np.uint16,
        np.uint32,
        np.uint64,
        np.float16,
        np.float32,
        np.float64,
    )
}
_ALIASES: dict[str, np.dtype] = dict(ALLOWED_DTYPES)
for _dt in list(ALLOWED_DTYPES.values()):
    _ALIASES[_dt.name] = _dt  # "float32", "bool", ...
    if _dt.str.startswith("|"):
        _ALIASES["<" + _dt.str[1:]] = _dt  # "<u1", "<i1", "<b1"
_ALLOWED_KINDS = set("biuf")


class WireError(ValueError):
    """A message that cannot be encoded or decoded under the wire spec."""


class NestingError(WireError):
    """A well-formed message nested deeper than :data:`MAX_DEPTH`."""


def _too_deep(depth: int | None = None) -> NestingError:
    got = f"{depth} levels" if depth is not None else "deeper than the parser's stack"
    return NestingError(f"message nests maps/arrays {got} deep; at most {MAX_DEPTH} levels are allowed")


def check_depth(obj: Any, limit: int = MAX_DEPTH) -> None:
    """:class:`NestingError` when ``obj`` nests maps/lists deeper than ``limit``.

    Iterative, so it cannot itself overflow the stack; the per-act message (a flat map of
    an ndarray and scalars) costs one pass over a handful of values."""
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if d > limit:
            raise _too_deep(d)
        children = o.values() if isinstance(o, dict) else o
        for c in children:
            if isinstance(c, (dict, list)):
                stack.append((c, d + 1))


# -- ndarrays ------------------------------------------------------------------------------
def _wire_dtype(dt: np.dtype) -> np.dtype:
    """The whitelisted little-endian dtype for ``dt`` (same kind and size), or WireError."""
    allowed = ", ".join(ALLOWED_DTYPES)
    if dt.kind not in _ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise WireError(f"dtype {dt!s} is not allowed on the wire (allowed: {allowed})")
    le = dt.newbyteorder("<").str
    if le not in ALLOWED_DTYPES:
        raise WireError(f"dtype {dt!s} is not allowed on the wire (allowed: {allowed})")
    return ALLOWED_DTYPES[le]


# Native little-endian whitelisted dtypes -> their wire string: the encoder's fast path.
_WIRE_STR: dict[np.dtype, str] = {dt: dt.str for dt in ALLOWED_DTYPES.values()}
_ND_KEYS = frozenset((NDARRAY_KEY, "dtype", "shape", "data"))


def pack_ndarray(a: np.ndarray) -> dict[str, Any]:
    """The wire map of an ndarray (refuses non-numeric dtypes)."""
    s = _WIRE_STR.get(a.dtype)
    # Why a fast path: on the per-act path each numpy call costs tens of microseconds
    # with caches cold after a forward; a whitelisted C-contiguous array needs none.
    if s is not None and a.flags.c_contiguous and a.ndim <= MAX_NDIM:
        return {NDARRAY_KEY: True, "dtype": s, "shape": list(a.shape), "data": a.tobytes()}
    dt = _wire_dtype(a.dtype)
    if a.ndim > MAX_NDIM:
        raise WireError(f"ndarray has {a.ndim} dimensions; at most {MAX_NDIM} are allowed")
    a = np.asarray(a, dtype=dt, order="C")  # (ascontiguousarray would make 0-d arrays 1-d)
    return {NDARRAY_KEY: True, "dtype": dt.str, "shape": list(a.shape), "data": a.tobytes()}


def unpack_ndarray(m: dict[Any, Any], *, data_b64: bool = False) -> np.ndarray:
    """The ndarray of a wire map; raises :class:`WireError` on any rule broken."""
    if len(m) == 4 and not data_b64:
        # Why a fast path: every act carries one 1-D array (the observation, the action);
        # checked here in a handful of operations, where the general checks below take
        # several times longer with caches cold after a forward.
        dtype, shape, data = m.get("dtype"), m.get("shape"), m.get("data")
        if (m.get(NDARRAY_KEY) is True and type(dtype) is str and type(shape) is list and len(shape) == 1
                and type(data) is bytes):
            dt, n = _ALIASES.get(dtype), shape[0]
            if dt is not None and type(n) is int and n >= 0 and n * dt.itemsize == len(data):
                return np.frombuffer(data, dtype=dt)
    if m.get(NDARRAY_KEY) is not True:
        raise WireError(f"ndarray map needs {NDARRAY_KEY!r}: true")
    if m.keys() != _ND_KEYS:
        extra = set(m) - _ND_KEYS
        missing = _ND_KEYS - set(m)
        raise WireError(
            f"ndarray map must have exactly the keys __ndarray__, dtype, shape, data"
            f"{'; missing ' + ', '.join(sorted(missing)) if missing else ''}"
            f"{'; unexpected ' + ', '.join(sorted(map(str, extra))) if extra else ''}"
        )
    dtype, shape, data = m["dtype"], m["shape"], m["data"]
    if not isinstance(dtype, str) or dtype not in _ALIASES:
        raise WireError(f"ndarray dtype {dtype!r} is not allowed (allowed: {', '.join(ALLOWED_DTYPES)})")
    dt = _ALIASES[dtype]
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM:
        raise WireError(f"ndarray shape must be a list of at most {MAX_NDIM} ints, got {shape!r}")
    if data_b64:  # JSON: 39.0 is the integer 39 there (as JSON Schema has it)
        shape = [int(d) if isinstance(d, float) and d.is_integer() else d for d in shape]
    n = 1
    for d in shape:
        if not isinstance(d, int) or isinstance(d, bool) or d < 0:
            raise WireError(f"ndarray shape must hold ints >= 0, got {shape!r}")
        n *= d
    if data_b64 and isinstance(data, str):
        try:
            data = base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError):
            raise WireError("ndarray data is not valid base64") from None
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"ndarray data must be bytes (msgpack bin), got {type(data).__name__}")
    if n * dt.itemsize != len(data):
        raise WireError(
            f"ndarray data has {len(data)} bytes but shape {list(shape)} x itemsize {dt.itemsize} "
            f"needs {n * dt.itemsize}"
        )
    a = np.frombuffer(data, dtype=dt)
    return a if len(shape) == 1 else a.reshape(tuple(shape))


# -- msgpack -------------------------------------------------------------------------------
def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return pack_ndarray(obj)
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in _ALLOWED_KINDS:
            raise WireError(f"numpy scalar of dtype {obj.dtype} is not allowed on the wire")
        return obj.item()
    if isinstance(obj, (tuple, set, frozenset)):
        return list(obj)
    raise WireError(f"cannot encode an object of type {type(obj).__name__} (no pickle on the wire)")


def _arrays_in(obj: Any) -> Any:
    """``obj`` (a freshly parsed message) with its ndarray maps turned into arrays, in
    place, and its nesting checked (:class:`NestingError`): one iterative pass, where an
    ``object_hook`` would call back into Python for every map and a depth check walk
    the message again.  An ndarray map counts as a leaf, as :func:`check_depth` has it."""
    if type(obj) is dict:
        if NDARRAY_KEY in obj:
            return unpack_ndarray(obj)
    elif type(obj) is not list:
        return obj
    stack = [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if d > MAX_DEPTH:
            raise _too_deep(d)
        for k, c in (o.items() if type(o) is dict else enumerate(o)):
            tc = type(c)
            if tc is dict:
                if NDARRAY_KEY in c:
                    o[k] = unpack_ndarray(c)
                else:
                    stack.append((c, d + 1))
            elif tc is list:
                stack.append((c, d + 1))
    return obj


def _ext_hook(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack ext type {code} is not allowed")


# One Packer per thread: msgpack.packb builds a new one (and its buffer) for every message.
# A Packer resets itself after each message, and after a failed one.
_packers = threading.local()


def encode(obj: Any) -> bytes:
    """One msgpack message; ndarrays become wire maps."""
    try:
        packer = _packers.packer
    except AttributeError:
        packer = _packers.packer = msgpack.Packer(default=_default, use_bin_type=True)
    try:
        return packer.pack(obj)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"cannot encode message: {e}") from None


def decode(data: bytes | bytearray | memoryview) -> Any:
    """Parse one msgpack message (ndarray maps become numpy arrays)."""
    if len(data) == 0:
        raise WireError("empty body: expected one msgpack message")
    try:
        obj = msgpack.unpackb(data, raw=False, use_list=True, strict_map_key=False, ext_hook=_ext_hook)
    except WireError:
        raise
    except msgpack.ExtraData:
        raise WireError("body holds more than one msgpack message") from None
    except msgpack.StackError:  # deeper than the C parser's own stack (about 1000 levels)
        raise _too_deep() from None
    except (ValueError, TypeError, msgpack.UnpackException, RecursionError) as e:
        raise WireError(f"body is not a valid msgpack message ({type(e).__name__}: {e})") from None
    except Exception as e:  # noqa: BLE001 - any parser failure is a bad body
        raise WireError(f"body is not a valid msgpack message ({type(e).__name__})") from None
    return _arrays_in(obj)


# -- JSON ----------------------------------------------------------------------------------
def to_jsonable(obj: Any) -> Any:
    """Replace ndarrays (and numpy scalars) by nested lists / numbers, recursively."""
    if isinstance(obj, np.ndarray):
        _wire_dtype(obj.dtype)
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None  # JSON has no NaN/Inf
    return obj


def encode_json(obj: Any) -> bytes:
    try:
        return json.dumps(to_jsonable(obj), separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as e:
        raise WireError(f"cannot encode JSON message: {e}") from None


def _json_hook(m: dict[str, Any]) -> Any:
    if NDARRAY_KEY in m:
        return unpack_ndarray(m, data_b64=True)
    return m


def _no_constants(name: str) -> Any:
    raise WireError(f"JSON constant {name} is not allowed (numbers must be finite)")


def decode_json(data: bytes | bytearray | memoryview) -> Any:
    if len(data) == 0:
        raise WireError("empty body: expected one JSON document")
    try:
        obj = json.loads(bytes(data), object_hook=_json_hook, parse_constant=_no_constants)
    except WireError:
        raise
    except RecursionError:  # deeper than Python's stack
        raise _too_deep() from None
    except ValueError as e:
        raise WireError(f"body is not valid JSON ({e})") from None
    if isinstance(obj, (dict, list)):
        check_depth(obj)
    return obj
