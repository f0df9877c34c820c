"""``RemoteSession``: what the client knows of its session on the server, and each
session request tried once (no retries, no recovery: :mod:`rnrdp_client.recovery` and
:mod:`rnrdp_client.waiting` add those).

Observations go as numpy arrays: a state vector ``(obs_dim,)`` or a dict of arrays
holding ``"state"`` (``(obs_dim,)``) and camera images; float64 is sent as float32,
which the server computes in anyway.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rnrdp_client.errors import BadRequest, ServerUnavailable, SessionLost
from rnrdp_client.transport import Transport

__all__ = ["RemoteSession", "obs_payload"]


def obs_payload(obs: Any) -> Any:
    """``obs`` as the wire sends it: numeric arrays, float64 narrowed to float32."""
    if isinstance(obs, dict):
        return {str(k): _array(v) for k, v in obs.items()}
    return _array(obs)


def _array(x: Any) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype == np.float64:
        a = a.astype(np.float32)  # the server computes in float32 anyway
    elif a.dtype.kind not in "biuf":
        raise TypeError(f"observation arrays must be numeric, got dtype {a.dtype}")
    return a


def reset_msg(obs: Any, seed: int | None) -> dict:
    """The body of a reset: the seed if given, the first observation if given."""
    msg: dict[str, Any] = {}
    if seed is not None:
        msg["seed"] = seed
    if obs is not None:
        msg["obs"] = obs_payload(obs)
    return msg


class RemoteSession:
    """One session of ``model`` reached through ``transport``.

    ``session_id`` is the caller's, or ``None`` until the server names one at the first
    create.  ``live``: the server is known to hold the session.  After :meth:`forget` the
    next request places and creates it again; a server-named id is named anew then.
    """

    def __init__(self, transport: Transport, model: str, seed: int, session_id: str | None):
        self.transport = transport
        self.model = model
        self.seed = seed
        self.session_id = session_id
        self.live = False
        self.replica_seen: str | None = None  # named by the last reply (HTTP: the proxy's choice)
        self._own_id = session_id is not None  # kept across re-creations; a server-named one is not
        self._stale_id = False  # the server-named id of a lost session: the next create names a new one

    @property
    def replica_id(self) -> str | None:
        return self.transport.replica or self.replica_seen

    def create(self, first_obs: Any = None) -> dict:
        """Create the session (laddered on ``first_obs`` if given); one of this id that
        exists already is reset instead."""
        msg: dict[str, Any] = {"model": self.model, "seed": self.seed}
        if self.session_id is not None and not self._stale_id:
            msg["session_id"] = self.session_id
        if first_obs is not None:
            msg["obs"] = obs_payload(first_obs)
        try:
            info = self.transport.create(self.model, msg)
        except BadRequest as e:
            if e.code != "session_conflict" or "session_id" not in msg:
                raise
            info = self.transport.reset(self.model, self.session_id, reset_msg(first_obs, self.seed))
        self.session_id = info.get("session_id", self.session_id)
        self._stale_id = False
        self.replica_seen = info.get("replica_id", self.replica_seen)
        self.live = True
        return info

    def act(self, payload: Any) -> dict:
        """One act on ``payload`` (see :func:`obs_payload`); a session not yet named is
        created first (the server names it, and over Zenoh the least loaded replica holds it)."""
        msg: dict[str, Any] = {"obs": payload, "model": self.model}
        if self.session_id is None or self._stale_id:
            self.create()
        if not self.live:
            msg["seed"] = self.seed
        else:
            msg["create"] = False
        reply = self.transport.act(self.model, self.session_id, msg)
        self.live = True
        return reply

    def reset(self, seed: int | None, first_obs: Any) -> dict:
        return self.transport.reset(self.model, self.session_id, reset_msg(first_obs, seed))

    def get(self) -> dict:
        return self.transport.get(self.model, self.session_id)

    def delete(self) -> dict:
        return self.transport.delete(self.model, self.session_id)

    def forget(self) -> None:
        """The server no longer holds the session: the next request places and creates it
        again (a server-named id is named anew then; until then it names the lost one)."""
        self.live = False
        self.transport.replica = None
        self._stale_id = not self._own_id

    def follow(self, to: str | None = None) -> bool:
        """Address the session's requests to replica ``to`` (``None``: ask which replica
        holds it now) if that is another than now; whether it changed.  Only where the
        client addresses replicas (Zenoh) and the session is live there."""
        if self.transport.replica is None or not self.live or self.session_id is None:
            return False
        if to is None:
            to = self.transport.locate(self.model, self.session_id)
        if to is None or to == self.transport.replica:
            return False
        self.transport.replica = to
        self.replica_seen = to
        return True

    def replica_gone(self) -> list | None:
        """Over Zenoh, after a failed request: the replicas that answer offers now, if the
        session's replica is not among them (it stopped or was restarted: the session is
        lost); ``None`` if it may still be there, or nobody answers."""
        rid = self.transport.replica
        if rid is None:
            return None
        try:
            alive = sorted({str(o.get("replica_id")) for o in self.transport.offers(self.model)})
        except ServerUnavailable:
            return None
        return alive if alive and rid not in alive else None

    def lost_with_replica(self, alive: list, server: str) -> SessionLost:
        """Forget the session its gone replica held; the error that says so."""
        rid, sid = self.transport.replica, self.session_id
        self.forget()
        return SessionLost(
            404, "unknown_session",
            f"replica {rid!r}, which held session {sid!r}, no longer answers (replicas now: {', '.join(alive)}); "
            "create the session again (auto_recover=True or retry_s > 0 does it)",
            server,
        )
