"""rnrdp_client: a thin client of the rnrdp policy server (numpy + msgpack; zenoh for Zenoh).

Never imports torch.  See :mod:`rnrdp_client.client` for usage, :mod:`rnrdp_client.wire`
for the wire format and :mod:`rnrdp_client.protocol` for routes, key expressions and
error codes.  :class:`ZenohOptions` says how to reach a Zenoh server; a
:class:`~rnrdp_client.transport.Transport` is what :class:`PolicyClient` talks through.
"""

from rnrdp_client.client import PolicyClient, list_models
from rnrdp_client.options import ZenohOptions
from rnrdp_client.transport import Transport
from rnrdp_client.errors import (
    BadRequest,
    ClientClosed,
    ModelNotFound,
    RnrdpError,
    ServerError,
    ServerReplyError,
    ServerUnavailable,
    SessionBusy,
    SessionLost,
    Unauthorized,
)

__all__ = [
    "PolicyClient",
    "list_models",
    "ZenohOptions",
    "Transport",
    "RnrdpError",
    "ClientClosed",
    "ServerUnavailable",
    "ServerReplyError",
    "BadRequest",
    "ModelNotFound",
    "SessionBusy",
    "SessionLost",
    "ServerError",
    "Unauthorized",
]
