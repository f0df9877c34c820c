"""``PolicyClient``: one control session on an rnrdp policy server, over HTTP or Zenoh.

Needs numpy and msgpack (plus zenoh for Zenoh servers) -- never torch.  HTTP goes over
one kept-alive connection with the lean HTTP/1.1 of :mod:`rnrdp_client.http11` (about
0.13 ms less per request than ``http.client``, which is used for https only).

::

    from rnrdp_client import PolicyClient
    with PolicyClient("http://127.0.0.1:8000", model="relocate-rnrdp", seed=0) as pc:
        pc.create(first_obs=obs)          # optional: ladder before the loop starts
        while not done:
            action = pc.act(obs)          # (action_dim,) float32
            print(pc.last_timing)         # rtt_ms, queue_ms, compute_ms, nfe, step, ...
        pc.reset()                        # next episode

Server strings: ``http://HOST:PORT`` (or https), ``zenoh`` (Zenoh defaults: peer mode,
multicast scouting) and ``zenoh:ENDPOINT[,ENDPOINT...]`` (connect there, scouting off),
e.g. ``zenoh:tcp/127.0.0.1:7447``.  ``zenoh=ZenohOptions(mode="client")`` talks through
a router (:class:`~rnrdp_client.options.ZenohOptions`: mode, connect, prefix, config file,
multicast; the older ``zenoh_mode=`` / ``zenoh_prefix=`` / ``zenoh_config=`` /
``zenoh_multicast=`` keywords still work).

API keys: ``api_key=`` (default: the ``RNRDP_API_KEY`` environment variable) is sent with
every request, as ``Authorization: Bearer KEY`` over HTTP and in the query attachment
over Zenoh; a server with ``--api-keys`` refuses requests without a known one
(:class:`~rnrdp_client.errors.Unauthorized`).

``wait`` says how the calling thread waits for a reply:

* ``"auto"`` (the default) polls for the first 50 ms of a call (``AUTO_SPIN_S``), then
  sleeps in the kernel.  At most one call per spare core polls at once (a process on
  ``n`` usable cores lets ``n - 1`` calls poll; the others, and every call on one
  core, sleep at once).
* ``"spin"`` polls for the whole call, whatever else the process does.
* ``"block"`` always sleeps in the kernel.

Polling yields the core to any other runnable thread between polls.  It keeps the CPU
awake, so the reply is seen a wake-up sooner (0.1-0.2 ms on a virtual machine, where
waking an idle vCPU is slow) at the price of a busy core while the call lasts: with
RNR-DP that is the server's forward time, most of every control period.  Pass
``wait="block"`` where that core is wanted for something else (:mod:`rnrdp_client.polling`).

The parts: this module holds the user-facing :class:`PolicyClient` and
:func:`list_models`; :mod:`rnrdp_client.transport` the ``Transport`` protocol, with
:mod:`rnrdp_client.http_transport` and :mod:`rnrdp_client.zenoh_transport` implementing
it; :mod:`rnrdp_client.session` the session's state; :mod:`rnrdp_client.recovery` what an
act does when the session is lost; :mod:`rnrdp_client.waiting` the wait for a server to
come up or back.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from rnrdp_client import recovery
from rnrdp_client.errors import ClientClosed, ModelNotFound, RnrdpError, SessionLost
# re-exported (noqa: F401): names other code imported from the one-module client
from rnrdp_client.http_transport import HttpTransport, _error_of  # noqa: F401
from rnrdp_client.options import API_KEY_ENV, ZenohOptions, resolve_api_key, zenoh_options  # noqa: F401
from rnrdp_client.polling import AUTO_SPIN_S, WAITS, check_wait, poll_readable, polled_replies, usable_cores  # noqa: F401
from rnrdp_client.polling import Poll as _Poll  # noqa: F401
from rnrdp_client.protocol import id_refusal, valid_id
from rnrdp_client.session import RemoteSession
from rnrdp_client.session import obs_payload as _obs_payload
from rnrdp_client.transport import Transport, check_server, connect
from rnrdp_client.waiting import until_up
from rnrdp_client.zenoh_transport import ZENOH_RECONNECT, ZenohTransport  # noqa: F401

__all__ = ["PolicyClient", "list_models", "connect", "check_server", "ZenohOptions"]

# the names of the one-module client, kept for code that imports them from here
_check_wait = check_wait
_poll_readable = poll_readable
_polled_replies = polled_replies


def list_models(
    server: str,
    timeout_s: float = 10.0,
    *,
    zenoh: ZenohOptions | None = None,
    zenoh_mode: str | None = None,
    zenoh_prefix: str | None = None,
    zenoh_config: str | None = None,
    zenoh_multicast: bool | None = None,
    api_key: str | None = None,
) -> list[dict]:
    """Every model the server serves; over Zenoh, of every replica, waiting (at most
    ``timeout_s``) for replicas still being discovered.  One entry per model name, with
    ``replicas``: the ids of the replicas that serve it.  ``zenoh`` / ``zenoh_*`` and
    ``api_key``: as for :class:`PolicyClient` (default key ``$RNRDP_API_KEY``)."""
    check_server(server)
    options = zenoh_options(
        zenoh, zenoh_mode=zenoh_mode, zenoh_prefix=zenoh_prefix, zenoh_config=zenoh_config, zenoh_multicast=zenoh_multicast
    )
    t = connect(server, timeout_s, api_key=resolve_api_key(api_key), zenoh=options)
    try:
        return t.models(gather=True)
    finally:
        t.close()


def _pick(models: list[dict], model: str | None) -> dict:
    """The ``/models`` entry of ``model``; with ``None``, the only one served."""
    names = [m.get("name") for m in models]
    if model is None:
        if len(models) == 1:
            return models[0]
        raise ModelNotFound(400, "model_required", f"the server serves several models {names}; pass model=")
    for m in models:
        if m.get("name") == model:
            return m
    raise ModelNotFound(404, "unknown_model", f"model {model!r} is not served; served: {names}")


class PolicyClient:
    """One control session.  Not for concurrent use from several threads (calls are
    serialised by a lock).

    ``metadata`` is the model's ``/models`` entry, fetched when the client is made.
    ``last_timing`` after every act: ``rtt_ms`` (client round trip), ``queue_ms`` and
    ``compute_ms`` (server), ``server_ms``, ``nfe``, ``step``, ``batch``, ``recovered``,
    ``replica_id``.  ``wait`` is ``"auto"`` (poll, then sleep), ``"spin"`` or ``"block"``
    (see the module docstring).  ``zenoh``: a :class:`ZenohOptions` for Zenoh servers
    (or the separate ``zenoh_*`` keywords, not both).

    Sessions and replicas: without ``session_id`` the server names the session when it is
    created (``<replica id>.<hex>``, see :mod:`rnrdp_client.replicas`), so ``session_id``
    is ``None`` until the first :meth:`create` or :meth:`act`.  Over Zenoh the session is
    created on the replica with the fewest sessions and every later request goes to that
    replica alone (``replica_id``).

    Faults (:mod:`rnrdp_client.recovery`): with ``auto_recover=True`` a lost session
    (evicted, or the server restarted) is created again and re-laddered on the current
    observation; ``recoveries`` counts it.  ``retry_s`` (default 30 with ``auto_recover``,
    else 0) retries a ``ServerUnavailable`` with backoff for up to that many seconds
    (:mod:`rnrdp_client.waiting`); a session the outage lost (the server restarted, or its
    Zenoh replica is gone) is then re-created and re-laddered, and each outage a call rode
    out is recorded in ``outages``.
    """

    def __init__(
        self,
        server: str,
        model: str | None = None,
        session_id: str | None = None,
        seed: int = 0,
        timeout_s: float = 10.0,
        auto_recover: bool = False,
        *,
        retry_s: float | None = None,
        wait: str = "auto",
        delete_on_close: bool = True,
        zenoh: ZenohOptions | None = None,
        zenoh_mode: str | None = None,
        zenoh_prefix: str | None = None,
        zenoh_config: str | None = None,
        zenoh_multicast: bool | None = None,
        api_key: str | None = None,
    ):
        if session_id is not None and not valid_id(session_id):
            raise ValueError(id_refusal(session_id, "session_id"))
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise TypeError(f"seed must be an int, got {type(seed).__name__}")
        if retry_s is not None and not retry_s >= 0:
            raise ValueError(f"retry_s must be >= 0, got {retry_s!r}")
        self.server = server
        self.timeout_s = timeout_s
        self.auto_recover = auto_recover
        self.retry_s = float(retry_s) if retry_s is not None else (30.0 if auto_recover else 0.0)
        self.delete_on_close = delete_on_close
        self.recoveries = 0
        self.outages: list[dict] = []
        self.last_timing: dict[str, Any] = {}
        self._lock = threading.RLock()
        self._closed = False
        self.wait = check_wait(wait)
        self.zenoh = zenoh_options(
            zenoh, zenoh_mode=zenoh_mode, zenoh_prefix=zenoh_prefix, zenoh_config=zenoh_config, zenoh_multicast=zenoh_multicast
        )
        transport = connect(server, timeout_s, wait, api_key=resolve_api_key(api_key), zenoh=self.zenoh)
        try:
            models = until_up(self.retry_s, "models", transport.models, outages=self.outages)
            self.metadata: dict = _pick(models, model)
        except BaseException:
            transport.close()
            raise
        self.model: str = self.metadata["name"]
        self._session = RemoteSession(transport, self.model, int(seed), session_id)

    # -- the session's state, kept on the RemoteSession ------------------------------------
    @property
    def session_id(self) -> str | None:
        return self._session.session_id

    @session_id.setter
    def session_id(self, value: str | None) -> None:
        self._session.session_id = value

    @property
    def seed(self) -> int:
        return self._session.seed

    @seed.setter
    def seed(self, value: int) -> None:
        self._session.seed = int(value)

    @property
    def _live(self) -> bool:  # the server is known to hold this session
        return self._session.live

    @_live.setter
    def _live(self, value: bool) -> None:
        self._session.live = value

    @property
    def _t(self) -> Transport:
        return self._session.transport

    @property
    def transport(self) -> Transport:
        """The :class:`~rnrdp_client.transport.Transport` the session's requests go through."""
        return self._session.transport

    @property
    def replica_id(self) -> str | None:
        """The replica holding the session: chosen by the client over Zenoh, named by the
        last reply over HTTP."""
        return self._session.replica_id

    _pick = staticmethod(_pick)

    def _check_open(self) -> None:
        if self._closed:
            raise ClientClosed(
                f"this PolicyClient (session {self.session_id}) is closed; make a new PolicyClient to go on"
            )

    def _until_up(self, op: str, call, *args):
        return until_up(self.retry_s, op, call, *args, outages=self.outages)

    def _count_recovery(self) -> None:
        self.recoveries += 1

    # -- session ops ------------------------------------------------------------------------
    def create(self, first_obs: Any = None) -> dict:
        """Create the session on the server now; with ``first_obs`` it ladders on it, so
        the first :meth:`act` costs one NFE.  An existing session of this id is reset."""
        with self._lock:
            self._check_open()
            return self._until_up("create", self._session.create, first_obs)

    def act(self, obs: Any) -> np.ndarray:
        """The action (``(action_dim,)`` float32) for the newest observation ``obs``: a state
        vector ``(obs_dim,)``, or a dict of arrays holding ``"state"``.  After :meth:`close`:
        :class:`ClientClosed`.  A lost session or an outage is handled as
        :mod:`rnrdp_client.recovery` says."""
        with self._lock:
            if self._closed:
                self._check_open()
            payload = _obs_payload(obs)
            s = self._session
            t0 = time.perf_counter()
            try:
                # the first attempt is made here, so an act that needs no recovery pays nothing for it
                reply, extra_nfe, recovered = s.act(payload), 0, False
            except recovery.RECOVERABLE as e:
                started = time.monotonic() - (time.perf_counter() - t0)
                reply, extra_nfe, recovered = recovery.recover_act(
                    e, s, payload, obs, auto_recover=self.auto_recover, retry_s=self.retry_s, server=self.server,
                    started=started, outages=self.outages, on_recreate=self._count_recovery,
                )
            rtt = (time.perf_counter() - t0) * 1e3
            timing = reply.get("timing") or {}
            s.replica_seen = reply.get("replica_id", s.replica_seen)
            self.last_timing = {
                "rtt_ms": rtt,
                "queue_ms": timing.get("queue_ms"),
                "compute_ms": timing.get("compute_ms"),
                "server_ms": timing.get("server_ms"),
                "batch": timing.get("batch"),
                "nfe": int(reply.get("nfe", 0)) + extra_nfe,
                "step": int(reply.get("step", -1)),
                "recovered": recovered,
                "replica_id": s.replica_seen,
            }
            return np.array(reply["action"], dtype=np.float32)

    def reset(self, seed: int | None = None, first_obs: Any = None) -> dict | None:
        """Start a new episode: fresh buffer and history (same seed unless given).  With
        ``first_obs`` it ladders at once."""
        with self._lock:
            self._check_open()
            if seed is not None:
                self.seed = int(seed)
            return self._until_up("reset", recovery.reset, self._session, seed, first_obs)

    def info(self) -> dict:
        """The server's summary of this session (``GET /session/{id}``)."""
        with self._lock:
            self._check_open()
            if self.session_id is None:
                raise SessionLost(404, "unknown_session", "this client has not created its session yet (no create or act)")
            return self._until_up("info", self._session.get)

    def health(self) -> dict:
        """The server's health summary (``GET /healthz``)."""
        with self._lock:
            self._check_open()
            return self._until_up("health", self._t.health)

    def close(self) -> None:
        """Delete the session on the server (best effort) and close the connection; the
        client cannot be used after it (:class:`ClientClosed`)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._session.live and self.delete_on_close:
                try:
                    self._session.delete()
                except RnrdpError:
                    pass
            self._session.live = False
            self._t.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PolicyClient({self.server!r}, model={self.model!r}, session_id={self.session_id!r}, seed={self.seed})"
