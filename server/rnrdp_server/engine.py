"""The transport-neutral API: served models, sessions and cross-session batching.

This module is the facade the transports (HTTP, Zenoh) and the CLI use; the work is done by

* :mod:`rnrdp_server.sessions` -- the session table, quotas, tombstones, idle eviction;
* :mod:`rnrdp_server.scheduler` -- which jobs ride in a model's next forward (pure);
* :mod:`rnrdp_server.executor` -- stacking states, forwards in shards, warm-up (torch);
* :mod:`rnrdp_server.worker` -- every served model's worker loop and its one completion path;
* :mod:`rnrdp_server.replies` -- the reply bodies :mod:`rnrdp_server.schemas` documents.

Every served model has a :class:`ModelRunner` with one worker thread.  A session holds
one ``B = 1`` policy state (relay buffer or chunk queue, observation window, noise
counter, step count); requests are :class:`Job` objects queued on the session's model,
batched with the other sessions' (see :mod:`rnrdp_server.worker` and
:mod:`rnrdp_server.scheduler` for the batching window and the inline path).  A session's
actions depend only on its seed and observations (counter-based noise), so neither
batching nor the inline path changes results.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np

from rnrdp_client.protocol import id_refusal, valid_id, valid_name
from rnrdp_client.replicas import pinned_session_id
from rnrdp_server.config import ServeConfig
from rnrdp_server.errors import ApiError
from rnrdp_server.metrics import Metrics
from rnrdp_server.migration import Handoff, Migrator
from rnrdp_server.replica import default_replica_id
from rnrdp_server.replies import Done, deleted_reply, no_work_reply, with_status
from rnrdp_server.scheduler import STARVE_S, Job, Scheduler
from rnrdp_server.sessions import TRIM_EVERY_S, Session, SessionTable, malloc_trim, table_key
from rnrdp_server.validate import ACT_FIELDS, parse_act, parse_create, parse_reset
from rnrdp_server.worker import ModelRunner

__all__ = [
    "STARVE_S",
    "TRIM_EVERY_S",
    "ApiError",
    "Done",
    "Engine",
    "Job",
    "ModelRunner",
    "Scheduler",
    "ServedModel",
    "Session",
    "SessionTable",
    "runner_obs",
    "table_key",
]


_malloc_trim = malloc_trim  # the old private name


@dataclass
class ServedModel:
    """A policy under a served name (several names may share one network)."""

    name: str
    policy: Any  # rnrdp.policy.Policy
    checkpoint: str | None = None
    init: str | None = None
    precision: Any = None  # rnrdp.precision.PrecisionInfo (None: fp32, never checked)
    runtime: Any = None  # rnrdp.runtime.RuntimeInfo (None: torch)
    delay_source: str | None = None  # DP async / rtc, RNR-DP lookahead: how d was chosen (rnrdp_server.execution)
    latency_source: str | None = None  # DP: how its latency_steps L was chosen

    def metadata(self) -> dict:
        m = dict(self.policy.metadata())
        p = self.policy
        m["name"] = self.name
        m.setdefault("sampler", None)
        m.setdefault("num_inference_steps", None)
        if p.init is not None:
            m["init"] = p.init
        m["first_act_nfe"] = int(p.first_act_nfe)
        m["obs_keys"] = list(m["obs_spec"])
        m["device"] = str(p.device)
        m["compiled"] = p.compiled
        m.update(_precision_fields(self.precision))
        m["runtime"] = self.runtime.runtime if self.runtime is not None else "torch"
        m["runtime_detail"] = self.runtime.as_dict() if self.runtime is not None else None
        m["cuda_graphs"] = p.uses_cuda_graphs
        m["checkpoint"] = self.checkpoint
        if p.background or hasattr(p, "lookahead"):
            m["delay_source"] = self.delay_source
        if "latency_steps" in m:
            m["latency_source"] = self.latency_source
        return m


def _precision_fields(info) -> dict:
    """``/models``' precision fields (``--precision``, :mod:`rnrdp.precision`)."""
    if info is None:
        return {"precision": "fp32", "bf16_from_batch": None}
    d = info.as_dict()
    return {"precision": d.pop("precision"), "bf16_from_batch": d.pop("bf16_from_batch"), "precision_detail": d}


class Engine:
    """All served models and the session table; the transport-neutral API.

    Methods that may need the model (``act``, ``create``, ``reset`` with an obs) take a
    ``done(status, body)`` callback that is called exactly once, possibly from a worker
    thread; the others return the reply body.  Refusals raise :class:`ApiError` at once
    and change no state.
    """

    def __init__(self, models: list[ServedModel], cfg: ServeConfig | None = None, metrics: Metrics | None = None):
        if not models:
            raise ValueError("at least one model must be served")
        cfg = cfg or ServeConfig()
        if not cfg.replica_id:
            cfg = dataclasses.replace(cfg, replica_id=default_replica_id())
        self.cfg = cfg
        self.replica_id = cfg.replica_id
        self.metrics = metrics or Metrics()
        self.runners: dict[str, ModelRunner] = {}
        for m in models:
            if m.name in self.runners:
                raise ValueError(f"two models are named {m.name!r}")
            if not valid_name(m.name):
                raise ValueError(f"model name {m.name!r} must match [A-Za-z0-9_.-]{{1,64}}")
            self.runners[m.name] = ModelRunner(m, self.cfg, self.metrics)
        self.default_model = next(iter(self.runners)) if len(self.runners) == 1 else None
        self.instance = uuid.uuid4().hex[:12]
        self.started_at = time.time()
        self._sessions = SessionTable(self.cfg, self.metrics, list(self.runners))
        self._by_key = self._sessions.by_key
        self._lock = self._sessions.lock
        for r in self.runners.values():
            r.session_lock = self._lock  # background results are written back under it
        self._running = False
        self.migrator = Migrator(self)  # sessions in and out: drain, state dir, hand-offs

    # -- lifecycle ------------------------------------------------------------------------
    def start(self, warmup: bool = True, timeout: float = 120.0) -> None:
        for r in self.runners.values():
            r.start(warmup)
        for r in self.runners.values():
            r.wait_ready(timeout)
        self.migrator.restore_all()
        self._sessions.start_janitor()
        self._running = True

    def drain(self, handoff: Handoff | None = None, timeout_s: float | None = None) -> dict:
        """Stop taking work, let the acts in flight finish, and hand every session to
        another replica (``handoff``) or write it to the state dir
        (:meth:`rnrdp_server.migration.Migrator.drain`)."""
        return self.migrator.drain(handoff, timeout_s)

    def adopt(self, data: bytes, model: str | None = None, via: str = "hand-off") -> dict:
        """Take the session of the state record ``data`` (another replica's hand-off; of
        ``model`` when given); its summary.  422 ``invalid_request`` for a record that does
        not fit this server."""
        from rnrdp_server.state_store import StateError

        with self._lock:
            try:
                s = self.migrator.adopt(data, via, model)
            except StateError as e:
                raise ApiError("invalid_request", f"state record refused: {e}") from None
            return s.summary()

    def holds(self, sid: str, owner: str | None) -> bool:
        """Whether this server holds session ``sid`` of ``owner`` now (Zenoh ``locate``)."""
        with self._lock:
            return table_key(sid, owner) in self._sessions

    def stop(self) -> None:
        self._running = False
        self.migrator.close()
        self._sessions.stop_janitor()
        for r in self.runners.values():
            r.stop()

    # -- helpers --------------------------------------------------------------------------
    def _runner(self, model: Any) -> ModelRunner:
        if model is None:
            if self.default_model is None:
                raise ApiError(
                    "model_required", f"this server serves several models ({', '.join(self.runners)}): name one with 'model'"
                )
            return self.runners[self.default_model]
        if not isinstance(model, str):
            raise ApiError("invalid_request", f"'model' must be a string, got {type(model).__name__}")
        r = self.runners.get(model)
        if r is None:
            raise ApiError("unknown_model", f"unknown model {model!r}; served: {', '.join(self.runners)}")
        return r

    def _lookup(self, sid: str, owner: str | None, changes: bool = True) -> Session:
        """Caller holds the lock.  A session of this server that is on its way elsewhere
        (draining), or one another replica left in the state dir, is found here too;
        ``changes``: the request would change the session (refused while draining)."""
        s = self._sessions.get(table_key(sid, owner))
        if s is None:
            s = self.migrator.from_dir(table_key(sid, owner), sid)
        if s is None:
            return self._sessions.lookup(sid, owner, self.replica_id)
        if changes:
            self._refuse_if_draining(s)
        return s

    def _refuse_if_draining(self, s: Session) -> None:
        if self.migrator.draining:
            raise ApiError(
                "session_moving", f"this replica is draining (a restart or upgrade): session {s.id!r} continues on the "
                "replica that takes it, or here after the restart; retry in a moment",
            )

    def _check_id(self, sid: Any) -> str:
        if not valid_id(sid):
            raise ApiError("invalid_id", id_refusal(sid))
        return sid

    def _new_session(self, sid: str, runner: ModelRunner, seed: int, owner: str | None) -> Session:
        """Caller holds the lock."""
        return self._sessions.add(sid, runner, seed, owner)

    # -- API ------------------------------------------------------------------------------
    def act(self, sid: str, msg: Any, done: Done, inline: bool = False, owner: str | None = None,
            model: str | None = None) -> None:
        """``inline``: the caller's thread may run the act itself (see :meth:`ModelRunner.submit`);
        only for transports whose threads may be held for one forward.  ``owner``, here and
        in every session operation: the API key name of the request (``None``: open server);
        sessions of other owners are invisible to it.  ``model``: the model the transport's
        address names (a Zenoh key), which the message may repeat but not contradict."""
        # The steady state in a few operations (:meth:`_steady_act`); anything else takes the
        # full path, which decides and words every refusal.
        if type(msg) is dict and "obs" in msg and msg.keys() <= ACT_FIELDS:
            with self._lock:
                s = self._by_key.get(sid if owner is None else f"{owner}/{sid}")
                job = self._steady_act(s, msg, model, done) if s is not None else None
            if job is not None:
                self._submit(s, job, inline)
                return
        self._act_checked(sid, msg, done, inline, owner, model)

    def _steady_act(self, s: Session, msg: dict, model: str | None, done: Done) -> Job | None:
        """Caller holds the lock.  The act job of an idle session held here, addressed with
        its own model and seed (where named) while nothing drains, ``None`` otherwise.  The
        full path's checks then all pass (the table holds valid ids only: every way in
        checks them) but the observation's, which runs here as there."""
        name, seed = s.runner.name, msg.get("seed")
        steady = (
            not s.busy and not self.migrator.draining
            and (model is None or model == name) and msg.get("model", name) == name
            and (seed is None or (type(seed) is int and seed == s.seed))  # (a bool is no seed)
            and type(msg.get("create", True)) is bool
        )
        if not steady:
            return None
        obs = s.runner.check_obs(msg["obs"])  # ApiError: as the full path raises it
        s.busy = True
        s.last_used = time.monotonic()
        return Job("act", s, obs, done)

    def _act_checked(self, sid: str, msg: Any, done: Done, inline: bool, owner: str | None, model: str | None) -> None:
        """:meth:`act` with every check spelt out, in the order the refusals take."""
        self._check_id(sid)
        req = parse_act(msg)
        if model is not None:
            if req.model is not None and req.model != model:
                raise ApiError("invalid_request", f"payload names model {req.model!r} but the key names {model!r}")
            req.model = model
        with self._lock:
            key = table_key(sid, owner)
            s = self._sessions.get(key)
            if s is None:
                s = self.migrator.from_dir(key, sid)
            if s is None:
                if self._sessions.evicted(key) or not req.create:
                    self._lookup(sid, owner)  # raises evicted / unknown
                if self.migrator.draining:
                    raise ApiError("shutting_down", "this replica is draining (a restart or upgrade): create the session on another")
                runner = self._runner(req.model)
                obs = runner_obs(runner, req.obs)
                s = self._new_session(sid, runner, 0 if req.seed is None else req.seed, owner)
            else:
                self._refuse_if_draining(s)
                self._check_same(s, req.model, req.seed)
                obs = runner_obs(s.runner, req.obs)
                if s.busy and self._wait_behind(s, Job("act", s, obs, done)):
                    s.last_used = time.monotonic()
                    return
            s.busy = True
            s.last_used = time.monotonic()
        self._submit(s, Job("act", s, obs, done), inline)

    def create(self, msg: Any, done: Done, owner: str | None = None) -> None:
        req = parse_create(msg)
        sid = self._check_id(req.session_id) if req.session_id is not None else pinned_session_id(self.replica_id)
        with self._lock:
            if self.migrator.draining:
                raise ApiError("shutting_down", "this replica is draining (a restart or upgrade): create the session on another")
            if table_key(sid, owner) in self._sessions:
                raise ApiError("session_conflict", f"session {sid!r} already exists; reset it or pick another id")
            runner = self._runner(req.model)
            obs = runner_obs(runner, req.obs) if req.obs is not None else None
            s = self._new_session(sid, runner, 0 if req.seed is None else req.seed, owner)
            if obs is not None:
                s.busy = True
        if obs is None:
            done(201, no_work_reply(s))
            return
        self._submit(s, Job("prime", s, obs, with_status(done, 201)))

    def reset(self, sid: str, msg: Any, done: Done, owner: str | None = None) -> None:
        self._check_id(sid)
        req = parse_reset(msg)
        with self._lock:
            s = self._lookup(sid, owner)
            if s.busy:
                raise ApiError("session_busy", f"session {sid!r} has a request in flight; reset it after the reply")
            obs = runner_obs(s.runner, req.obs) if req.obs is not None else None
            if req.seed is not None:
                s.seed = req.seed
            s.step = 0
            s.last_used = time.monotonic()
            s.epoch += 1  # background work on the old state must not write it back
            if obs is None:
                s.state = None
            else:
                s.busy = True
        if obs is None:
            done(200, no_work_reply(s))
            return
        self._submit(s, Job("prime", s, obs, done, fresh=True))

    def get(self, sid: str, owner: str | None = None) -> dict:
        self._check_id(sid)
        with self._lock:
            s = self._lookup(sid, owner, changes=False)
            return s.summary()

    def sessions(self, owner: str | None = None) -> dict:
        """The summaries of ``owner``'s sessions (on an open server: every session)."""
        with self._lock:
            mine = [s.summary() for s in self._sessions if s.owner == owner]
        return {"sessions": mine}

    def take_queued(self, sid: str, owner: str | None = None) -> np.ndarray:
        """A synchronous DP session's actions still queued after its last act, ``(q, C_a)``
        float32 in the raw action space, taken as executed: its next act plans a new chunk
        on that act's observation.  For clients that execute a chunk themselves (openpi's
        ``infer``).  ``(0, C_a)`` for RNR-DP and for DP run in the background (async, rtc),
        whose chunks the server itself switches."""
        self._check_id(sid)
        with self._lock:
            s = self._lookup(sid, owner)
            if s.busy:
                raise ApiError("session_busy", f"session {sid!r} has a request in flight")
            policy, st = s.runner.policy, s.state
            ca = int(policy.cfg.action_dim)
            if st is None or not hasattr(st, "queue_left") or policy.background:
                return np.zeros((0, ca), np.float32)
            q, ta = int(st.queue_left[0]), int(st.queue.shape[1])
            rows = st.queue[0, ta - q :].clone()
            st.queue_left = st.queue_left.new_zeros(st.queue_left.shape)
            st.steps = st.steps + q  # executed, by the client
            s.step += q
        return policy.action_normalizer.unnormalize(rows).float().cpu().numpy()

    def delete(self, sid: str, owner: str | None = None) -> dict:
        self._check_id(sid)
        with self._lock:
            s = self._lookup(sid, owner)
            if s.busy:
                raise ApiError("session_busy", f"session {sid!r} has a request in flight; delete it after the reply")
            self._sessions.drop(s)
        return deleted_reply(s, self.replica_id)

    def models(self) -> dict:
        return {"models": [r.metadata for r in self.runners.values()], "default": self.default_model, "replica_id": self.replica_id}

    def model(self, name: str) -> dict:
        if not valid_name(name):
            raise ApiError("invalid_id", id_refusal(name, "model name", 64))
        return self._runner(name).metadata

    def health(self) -> dict:
        with self._lock:
            n = len(self._sessions)
            busy = sum(1 for s in self._sessions if s.busy)
        return {
            "status": "draining" if self.migrator.draining else "ok" if self._running else "stopping",
            "instance": self.instance,
            "replica_id": self.replica_id,
            "uptime_s": round(time.time() - self.started_at, 3),
            "models": list(self.runners),
            "sessions": n,
            "busy_sessions": busy,
            "max_sessions": self.cfg.max_sessions,
            "forwards": {name: r.forwards for name, r in self.runners.items()},
            "background_jobs": {name: r.background_jobs for name, r in self.runners.items() if r.background},
        }

    def session_count(self) -> int:
        return len(self._sessions)

    # -- internals ------------------------------------------------------------------------
    def _check_same(self, s: Session, model: Any, seed: int | None) -> None:
        if model is not None and model != s.runner.name:
            if not isinstance(model, str):
                raise ApiError("invalid_request", f"'model' must be a string, got {type(model).__name__}")
            raise ApiError("session_conflict", f"session {s.id!r} belongs to model {s.runner.name!r}, not {model!r}")
        if seed is not None and seed != s.seed:
            raise ApiError("session_conflict", f"session {s.id!r} has seed {s.seed}, not {seed}; reset it to change the seed")

    def _wait_behind(self, s: Session, job: Job) -> bool:
        """Caller holds the lock.  ``job`` queued behind busy ``s``'s act in flight (True), or
        False if ``s`` was answered meanwhile; 409 when ``--acts-in-flight`` are already in."""
        limit = self.cfg.acts_in_flight
        if limit > 1 and s.runner.wait_behind(job, limit):
            return True
        if not s.busy:
            return False
        more = f" ({limit} in flight, --acts-in-flight {limit})" if limit > 1 else ""
        raise ApiError("session_busy", f"session {s.id!r} already has a request in flight{more}; acts are not interleaved")

    def _submit(self, s: Session, job: Job, inline: bool = False) -> None:
        try:
            s.runner.submit(job, inline)
        except ApiError:
            s.busy = False
            raise

    def evict_idle(self) -> int:
        """Drop the sessions idle longer than ``session_ttl_s``; how many."""
        return self._sessions.evict_idle()


def runner_obs(runner: ModelRunner, obs: Any) -> "np.ndarray | dict[str, np.ndarray]":
    return runner.check_obs(obs)
