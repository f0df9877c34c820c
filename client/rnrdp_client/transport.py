"""The ``Transport`` protocol (what :class:`~rnrdp_client.PolicyClient` asks of a way to
reach the server) and :func:`connect`, which picks one for a server string.

Server strings: ``http://HOST:PORT`` (or https) gives an
:class:`~rnrdp_client.http_transport.HttpTransport`; ``zenoh`` (Zenoh defaults: peer
mode, multicast scouting) and ``zenoh:ENDPOINT[,ENDPOINT...]`` (connect there,
scouting off) give a :class:`~rnrdp_client.zenoh_transport.ZenohTransport`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol, runtime_checkable

from rnrdp_client.http_transport import HttpTransport
from rnrdp_client.options import ZenohOptions
from rnrdp_client.zenoh_transport import ZenohTransport

__all__ = ["Transport", "connect", "check_server"]


@runtime_checkable
class Transport(Protocol):
    """One way to reach the server.  Every method raises
    :class:`~rnrdp_client.errors.ServerUnavailable` when no reply comes and the matching
    :class:`~rnrdp_client.errors.ServerReplyError` for an error reply.  Messages are the
    dicts of the wire format (:mod:`rnrdp_client.wire`); observations in them are arrays,
    e.g. a state of shape ``(obs_dim,)``, and an act reply's ``action`` is ``(C_a,)``.
    """

    url: str  # names the server in errors
    replica: str | None  # the replica holding the session, where the client picks it (Zenoh); reset to re-place

    def models(self, gather: bool = False) -> list[dict]:
        """The served models, one entry per name (``gather``: of every replica that answers soon)."""

    def health(self) -> dict:
        """The server's health summary."""

    def offers(self, model: str) -> list[dict]:
        """Every replica's offer for a new session of ``model`` (empty where the server places sessions)."""

    def locate(self, model: str, sid: str) -> str | None:
        """The replica holding session ``sid`` now, where the client addresses replicas
        (Zenoh: after a hand-off); ``None``: not found, or the server side routes."""

    def place(self, model: str) -> str | None:
        """The replica the session goes to, chosen now if not yet; ``None``: the server's choice."""

    def create(self, model: str, msg: dict) -> dict:
        """Create a session (``msg``: model, seed, optional session_id and first obs)."""

    def act(self, model: str, sid: str, msg: dict) -> dict:
        """One act of session ``sid``: the reply holds ``action`` ``(C_a,)``, ``nfe``, ``step``, ``timing``."""

    def reset(self, model: str, sid: str, msg: dict) -> dict:
        """Start a new episode of session ``sid``."""

    def get(self, model: str, sid: str) -> dict:
        """The server's summary of session ``sid``."""

    def delete(self, model: str, sid: str) -> dict:
        """Delete session ``sid``."""

    def close(self) -> None:
        """Release the connection or Zenoh session; idempotent."""


def check_server(server: str) -> None:
    """ValueError unless ``server`` is a server string :func:`connect` takes; a bare
    ``HOST:PORT`` is told to add ``http://`` (or to use ``zenoh:``)."""
    if server.startswith(("http://", "https://")) or server == "zenoh" or server.startswith("zenoh:"):
        return
    if "://" not in server:
        raise ValueError(
            f"server {server!r} has no scheme: add http:// (http://{server}) for HTTP, "
            f"or use zenoh / zenoh:ENDPOINT (e.g. zenoh:tcp/{server}) for Zenoh"
        )
    raise ValueError(f"server must be http://HOST:PORT, https://HOST:PORT, zenoh or zenoh:ENDPOINT, got {server!r}")


# the keywords connect() took before ZenohOptions, named as ZenohTransport took them
_OLD_ZENOH_KW = {"mode": "mode", "prefix": "prefix", "config_file": "config_file", "multicast_scouting": "multicast"}


def _with_endpoints(server: str, options: ZenohOptions) -> ZenohOptions:
    endpoints = tuple(e for e in server[6:].split(",") if e) if server.startswith("zenoh:") else ()
    if not endpoints:
        return options
    if options.connect and options.connect != endpoints:
        raise ValueError(
            f"server {server!r} names Zenoh endpoints and so does ZenohOptions(connect={list(options.connect)!r}): "
            "name them once"
        )
    return dataclasses.replace(options, connect=endpoints)


def connect(
    server: str,
    timeout_s: float = 10.0,
    wait: str = "auto",
    api_key: str | None = None,
    *,
    zenoh: ZenohOptions | None = None,
    **zenoh_kw: Any,
) -> Transport:
    """The transport for a server string (see the module docstring); ``api_key`` goes
    with every request.  ``zenoh`` sets up a Zenoh one (``zenoh_kw``: the older
    ``mode=`` / ``prefix=`` / ``config_file=`` / ``multicast_scouting=`` keywords)."""
    check_server(server)
    unknown = set(zenoh_kw) - set(_OLD_ZENOH_KW)
    if unknown:
        raise TypeError(f"connect() got unexpected keyword arguments {sorted(unknown)}")
    if server.startswith(("http://", "https://")):
        return HttpTransport(server, timeout_s, wait, api_key=api_key)
    old = {_OLD_ZENOH_KW[k]: v for k, v in zenoh_kw.items() if v is not None}
    if zenoh is not None and old:
        raise ValueError("pass zenoh=ZenohOptions(...) or the separate Zenoh keywords, not both")
    options = _with_endpoints(server, zenoh if zenoh is not None else ZenohOptions(**old))
    return ZenohTransport(options, timeout_s, wait=wait, api_key=api_key)
