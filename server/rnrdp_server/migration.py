"""Sessions leaving and joining a server: the drain on SIGTERM, restore at start, adoption.

With ``rnrdp-serve --state-dir DIR`` a SIGTERM drains the server (:meth:`Migrator.drain`):

1. it stops taking work: creates get 503 ``shutting_down``, requests of its sessions 503
   ``session_moving`` (nothing about them changes: the client retries the same request);
2. the acts in flight finish (at most ``--drain-timeout-s``);
3. every session goes, as a state record (:mod:`rnrdp_server.state_store`), to another
   replica over Zenoh when one takes it (a *hand-off*), else to a file of ``DIR``;
4. until the process exits, a handed-off session's requests get 503 ``session_moved``
   naming its new replica.

At start (:meth:`Migrator.restore_all`) the server restores the files of ``DIR`` that are
its own or orphans (their writer is no longer draining); a replica sharing ``DIR`` also
takes a session's file when a request of it arrives (:meth:`Migrator.from_dir`: an HTTP
proxy that sends a draining replica's sessions elsewhere).  A restored or adopted session
continues exactly where it stopped: same buffer, window, step and noise counter, so its
actions are bit-identical to those of a session never moved, and it does not ladder again.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from rnrdp_client.replicas import replica_of
from rnrdp_server.errors import ApiError
from rnrdp_server.sessions import table_key
from rnrdp_server.state_store import (
    REFRESH_S,
    StateDir,
    StateError,
    check_record,
    model_fingerprint,
    parse_record,
    session_record,
)

if TYPE_CHECKING:
    from rnrdp_server.engine import Engine
    from rnrdp_server.sessions import Session
    from rnrdp_server.worker import ModelRunner

log = logging.getLogger("rnrdp_server.state")

Handoff = Callable[[str, bytes], "str | None"]  # (model, record) -> the replica that took it, or None


class Migrator:
    """The engine's side of sessions moving in and out (see the module docstring).  Every
    method that touches the session table expects the caller to hold the engine's lock,
    unless it says otherwise."""

    def __init__(self, engine: "Engine"):
        self.engine = engine
        cfg = engine.cfg
        self.dir = StateDir(cfg.state_dir, engine.replica_id) if cfg.state_dir else None
        self.draining = False
        self.moved: dict[str, str] = {}  # table key -> replica holding it now
        self.leaving: set[str] = set()  # table keys out of the table, not yet handed off or saved
        self._fingerprints: dict[str, str] = {}
        self._templates: dict[str, dict[str, torch.Tensor]] = {}
        self._closed = threading.Event()
        if self.dir is not None:
            self.dir.announce("starting")  # from before the restore: its files are its own

    # -- records --------------------------------------------------------------------------
    def fingerprint(self, runner: "ModelRunner") -> str:
        fp = self._fingerprints.get(runner.name)
        if fp is None:
            fp = self._fingerprints[runner.name] = model_fingerprint(runner.policy)
        return fp

    def _template(self, runner: "ModelRunner") -> dict[str, torch.Tensor]:
        t = self._templates.get(runner.name)
        if t is None:
            st = runner.policy.new_state(0)
            t = self._templates[runner.name] = {k: getattr(st, k) for k in st.to_tensors()}
        return t

    def record(self, s: "Session") -> bytes:
        """Session ``s`` (not busy) as a state record."""
        state = None
        if s.state is not None:
            state = {k: v.numpy() for k, v in s.state.to_tensors().items()}
        return session_record(
            session_id=s.id, owner=s.owner, model=s.runner.name, fingerprint=self.fingerprint(s.runner), seed=s.seed,
            step=s.step, nfe_total=s.nfe_total, created_at=s.created_at, holder=self.engine.replica_id, state=state,
        )

    def _check(self, data: bytes):
        """``(runner, Record)`` of a record this server can take; StateError naming why not."""
        msg = parse_record(data)
        runner = self.engine.runners.get(msg["model"])
        if runner is None:
            raise StateError(f"the state is of model {msg['model']!r}, which this server does not serve")
        tmpl = {k: v.cpu().numpy() for k, v in self._template(runner).items()}
        return runner, check_record(msg, runner.name, self.fingerprint(runner), tmpl)

    def adopt(self, data: bytes, via: str, model: str | None = None) -> "Session":
        """Make the session of record ``data`` (of ``model``, when given) one of this
        server's (caller holds the lock).  StateError for a record that does not fit;
        ApiError 409 when the id exists here, 429 over quota, 503 while draining."""
        if self.draining:
            raise ApiError("shutting_down", "this replica is draining: it takes no sessions")
        runner, rec = self._check(data)
        if model is not None and rec.model != model:
            raise StateError(f"the record is of model {rec.model!r}, the hand-off names {model!r}")
        table = self.engine._sessions
        key = table_key(rec.session_id, rec.owner)
        if key in table:
            raise ApiError("session_conflict", f"session {rec.session_id!r} exists here already")
        s = table.add(rec.session_id, runner, rec.seed, rec.owner)
        s.step, s.nfe_total, s.created_at = rec.step, rec.nfe_total, rec.created_at
        if rec.state is not None:
            tmpl = self._template(runner)
            fields = {k: torch.from_numpy(np.array(v)).to(tmpl[k].device) for k, v in rec.state.items()}
            s.state = runner.policy.state_cls.from_tensors(fields)
        self.moved.pop(key, None)
        if self.dir is not None:
            home = replica_of(rec.session_id)
            if home is not None and home != self.engine.replica_id:
                self.dir.lease(key, self.engine.replica_id)  # the home replica sends its requests here
        log.debug("adopted session %s (step %d) from %s via %s", rec.session_id, rec.step, rec.holder, via)
        return s

    # -- the state directory ----------------------------------------------------------------
    def restore_all(self) -> tuple[int, int]:
        """At start: restore this replica's files and the orphans (caller need not hold the
        lock).  ``(restored, skipped)``; each skipped file gets one log line."""
        if self.dir is None:
            return 0, 0
        ok = skipped = 0
        for p in sorted(self.dir.path.glob("*.state")):
            why = self._restore_file(p)
            if why is None:
                ok += 1
            elif why:
                skipped += 1
                log.warning("state file %s skipped: %s", p.name, why)
        if ok or skipped:
            log.info("restored %d session(s) from %s (%d skipped)", ok, self.dir.path, skipped)
        return ok, skipped

    def serving(self) -> None:
        """The transports are up: this replica answers for its sessions again."""
        if self.dir is not None:
            self.dir.announce("serving")
            threading.Thread(target=self._refresh_loop, name="rnrdp-announce", daemon=True).start()

    def _refresh_loop(self) -> None:
        while not self._closed.wait(REFRESH_S):
            self.dir.refresh()

    def close(self) -> None:
        """The process is about to exit: it no longer holds anything."""
        self._closed.set()
        if self.dir is not None:
            self.dir.announce(None)

    def _restore_file(self, p) -> str | None:
        """None: restored; "": not ours to take (left alone, silently); else why it was skipped."""
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            return ""  # another replica took it meanwhile
        try:
            msg = parse_record(data)
        except StateError as e:
            p.rename(p.with_suffix(".rejected"))  # kept for a look, never read again
            return f"{e} (renamed to {p.with_suffix('.rejected').name})"
        if msg["holder"] != self.engine.replica_id and self.dir.alive(msg["holder"]):
            return ""  # its replica is alive (draining now): for it, or whoever it hands them to
        try:
            self._check(data)
        except StateError as e:
            return str(e)  # another server's (left for it)
        with self.engine._lock:
            data = self.dir.take_file(p)
            if data is None:
                return ""
            try:
                self.adopt(data, via="restart")
            except (StateError, ApiError) as e:
                return f"{e} (the file is dropped)"
        return None

    def from_dir(self, key: str, sid: str) -> "Session | None":
        """A request of session ``key``, which this server does not hold: take it from the
        state directory if it is there (caller holds the lock).  Raises ApiError when the
        session is known to be elsewhere: ``session_moving`` while its replica drains,
        ``session_moved`` when another replica took it over.  The session of another
        replica that is alive is never "unknown" here: only that one can say so."""
        to = self.moved.get(key)
        if to is not None:
            raise ApiError("session_moved", f"session {sid!r} lives on replica {to!r} now; send its requests there",
                           moved_to=to)
        if key in self.leaving:
            raise ApiError("session_moving", f"session {sid!r} is being handed to another replica; retry in a moment")
        if self.draining:  # its file (if any) is for the replica that takes over, or this one restarted
            raise ApiError("session_moving", f"this replica is draining: session {sid!r} continues elsewhere or after "
                                             "the restart; retry in a moment")
        if self.dir is None:
            return None
        me = self.engine.replica_id
        home = replica_of(sid)
        foreign = home is not None and home != me
        holder = self.dir.leased_to(key)  # before the file: a replica writes the file, then drops its lease
        if holder is not None and holder != me:
            raise ApiError("session_moved", f"session {sid!r} lives on replica {holder!r} now; send its requests there",
                           moved_to=holder)
        if self.dir.file_of(key).exists():
            if foreign:  # before the file goes: its home replica, asked meanwhile, must see where it went
                self.dir.lease(key, me)
            data = self.dir.take(key)
            if data is not None:
                try:
                    return self.adopt(data, via="state dir")
                except ApiError:  # e.g. over quota here: the file stays for whoever can take it
                    self.dir.write(key, data)
                    if foreign:
                        self.dir.lease(key, None)
                    raise
                except StateError as e:
                    log.warning("state file of session %r skipped: %s", sid, e)
            if foreign:
                self.dir.lease(key, None)  # another replica took the file first, or it did not fit
        elif holder == me:
            self.dir.lease(key, None)  # stale: this replica no longer holds it
        state = self.dir.alive(home) if foreign else None
        if state is not None:
            # a proxy sent a live replica's session here: that one is draining or starting,
            # or the proxy's connection to it failed; only it can say "unknown"
            raise ApiError("session_moving", f"session {sid!r} belongs to replica {home!r} ({state}), not here: retry "
                                             f"(a proxy routes /session/{home}.* there)")
        return None

    # -- the drain --------------------------------------------------------------------------
    def drain(self, handoff: Handoff | None = None, timeout_s: float | None = None) -> dict:
        """Steps 1-3 of the module docstring (the caller must not hold the lock).  Returns
        ``{handed_off, saved, lost, seconds}``: ``lost`` are sessions still busy at the
        deadline, or with nowhere to go (no replica took them and no ``--state-dir``)."""
        eng = self.engine
        t0 = time.monotonic()
        timeout_s = eng.cfg.drain_timeout_s if timeout_s is None else timeout_s
        with eng._lock:
            self.draining = True
        if self.dir is not None:
            self.dir.announce("draining")
        deadline = t0 + timeout_s
        for r in eng.runners.values():
            r.pause_background()  # background forwards stop too: a record is a settled state
        while time.monotonic() < deadline:
            with eng._lock:
                if not any(s.busy for s in eng._sessions) and not any(r.background_jobs for r in eng.runners.values()):
                    break
            time.sleep(0.002)
        records, lost = [], 0
        with eng._lock:
            for s in list(eng._sessions):
                eng._sessions.drop(s)
                if s.busy:  # still in flight at the deadline: its state is not settled
                    lost += 1
                    continue
                self.leaving.add(s.key)
                records.append((s.key, s.runner.name, self.record(s)))
        handed = saved = 0
        for key, model, data in records:
            to = handoff(model, data) if handoff is not None else None
            with eng._lock:
                if to is not None:
                    self.moved[key] = to
                    handed += 1
                elif self.dir is not None:
                    self.dir.write(key, data)
                    self.dir.lease(key, None)  # the file is the session now
                    saved += 1
                else:
                    lost += 1
                self.leaving.discard(key)
        out = {"handed_off": handed, "saved": saved, "lost": lost, "seconds": round(time.monotonic() - t0, 3)}
        log.info("drained: %(handed_off)d session(s) handed off, %(saved)d saved, %(lost)d lost in %(seconds).3f s", out)
        return out
