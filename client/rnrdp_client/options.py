"""What a caller says about how to reach the server: :class:`ZenohOptions` and the API key.

``ZenohOptions`` gathers the Zenoh settings that :class:`~rnrdp_client.PolicyClient`,
:func:`~rnrdp_client.list_models` and :func:`~rnrdp_client.transport.connect` take as
``zenoh=``; the older separate keywords (``zenoh_mode=``, ``zenoh_prefix=``,
``zenoh_config=``, ``zenoh_multicast=``) still work and build one (:func:`zenoh_options`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

from rnrdp_client.protocol import DEFAULT_PREFIX

__all__ = ["ZenohOptions", "zenoh_options", "resolve_api_key", "API_KEY_ENV", "ZENOH_MODES"]

API_KEY_ENV = "RNRDP_API_KEY"
ZENOH_MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class ZenohOptions:
    """How the client's Zenoh session is opened.

    ``mode``: ``"peer"`` (default) or ``"client"`` (through a router).  ``connect``: the
    endpoints to connect to, e.g. ``("tcp/127.0.0.1:7447",)``; a server string
    ``zenoh:ENDPOINT[,ENDPOINT...]`` names them too (give them in one place).
    ``prefix``: the servers' key prefix.  ``config_file``: a Zenoh JSON5 config the
    other settings are written over.  ``multicast``: multicast scouting; ``None`` turns
    it on exactly when no endpoint is named.
    """

    mode: str = "peer"
    connect: tuple[str, ...] = field(default=())
    prefix: str = DEFAULT_PREFIX
    config_file: str | None = None
    multicast: bool | None = None

    def __post_init__(self) -> None:
        if self.mode not in ZENOH_MODES:
            raise ValueError(f"zenoh mode must be one of {ZENOH_MODES}, got {self.mode!r}")
        if isinstance(self.connect, str):  # one endpoint given bare: a tuple of its characters would be wrong
            object.__setattr__(self, "connect", (self.connect,))
        else:
            object.__setattr__(self, "connect", tuple(self.connect))
        if not all(isinstance(e, str) and e for e in self.connect):
            raise ValueError(f"zenoh connect endpoints must be non-empty strings, got {self.connect!r}")
        if not isinstance(self.prefix, str) or not self.prefix.strip("/"):
            raise ValueError(f"zenoh prefix must be a non-empty key expression, got {self.prefix!r}")
        if self.multicast is not None and not isinstance(self.multicast, bool):
            raise TypeError(f"zenoh multicast must be True, False or None, got {self.multicast!r}")

    @property
    def multicast_scouting(self) -> bool:
        """Whether multicast scouting is on (``multicast``, else: no endpoint named)."""
        return (not self.connect) if self.multicast is None else self.multicast


def zenoh_options(
    zenoh: ZenohOptions | None = None,
    *,
    zenoh_mode: str | None = None,
    zenoh_prefix: str | None = None,
    zenoh_config: str | None = None,
    zenoh_multicast: bool | None = None,
) -> ZenohOptions:
    """``zenoh``, or the options the separate ``zenoh_*`` keywords name (unnamed ones keep
    their defaults).  Both at once is a ValueError: one of them would be ignored."""
    legacy = {"mode": zenoh_mode, "prefix": zenoh_prefix, "config_file": zenoh_config, "multicast": zenoh_multicast}
    given = {k: v for k, v in legacy.items() if v is not None}
    if zenoh is not None:
        if not isinstance(zenoh, ZenohOptions):
            raise TypeError(f"zenoh= takes a ZenohOptions, got {type(zenoh).__name__}")
        if given:
            names = ", ".join(f"zenoh_{'config' if k == 'config_file' else k}=" for k in given)
            raise ValueError(f"pass zenoh=ZenohOptions(...) or {names}, not both")
        return zenoh
    return ZenohOptions(**given)


def resolve_api_key(api_key: str | None) -> str | None:
    """``api_key``, else ``$RNRDP_API_KEY`` (set and not empty), else ``None`` (no key sent)."""
    key = api_key if api_key is not None else (os.environ.get(API_KEY_ENV) or None)
    if key is not None and (not key or any(c.isspace() for c in key) or not (key.isascii() and key.isprintable())):
        # (never echo the key)
        raise ValueError("the API key is empty, or has whitespace or characters outside printable ASCII in it")
    return key or None
