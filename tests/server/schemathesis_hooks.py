"""Schemathesis hooks (``SCHEMATHESIS_HOOKS``) for :mod:`test_schema_fuzz`: msgpack bodies
both ways, with the project's own codec, so that msgpack replies are checked against the
schema too and not skipped."""

import msgpack
import schemathesis

from rnrdp_client import wire


@schemathesis.deserializer("application/msgpack")
def _msgpack_reply(ctx, response):
    # ndarrays become lists: the schema's ActReply.action admits a list of numbers
    return wire.to_jsonable(wire.decode(response.content))


def _fit(value):
    """Integers msgpack cannot hold (the fuzzer's out-of-range seeds) as floats: still out
    of range for the server, which must refuse them."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and not -(2**63) <= value < 2**64:
        return float(value) * 2  # *2: the nearest float may round back into range
    if isinstance(value, dict):
        return {k: _fit(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_fit(v) for v in value]
    return value


@schemathesis.serializer("application/msgpack")
def _msgpack_request(ctx, value):
    return msgpack.packb(_fit(value), use_bin_type=True)
