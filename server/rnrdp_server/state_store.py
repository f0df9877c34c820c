"""Sessions outside the process: the state record, its checks, and the state directory.

A session's whole state is plain tensors (:class:`rnrdp.state.SessionState`: observation
window, relay buffer or chunk queue, step and noise counters) plus a little bookkeeping
(id, owner, seed, step, NFEs).  :func:`session_record` turns it into one msgpack message
with explicit dtypes, shapes and bytes (:mod:`rnrdp_client.wire`), a few KB; the same
bytes go to a file of the state directory (``rnrdp-serve --state-dir``) on a graceful
stop, and to another replica over Zenoh in a hand-off.  :func:`check_record` reads one
back against a served model and refuses anything that does not fit exactly: another
format, another model (its :func:`model_fingerprint` differs), a missing or extra field,
a dtype or shape other than a fresh state's.  Nothing is ever unpickled.

The directory (:class:`StateDir`) holds one file per session, named by a digest of its
table key.  Writes are atomic (temporary file, fsync, rename, fsync of the directory); a
replica takes a file by renaming it to a name of its own first, so when several replicas
share the directory exactly one of them gets each session.  Next to the session files:

* ``<replica>.replica``: the replica's announcement (``starting``, ``serving``,
  ``draining``, with its pid and host): while it is alive, another replica asked for one of
  its sessions answers "retry" instead of "unknown" (only the home replica can say that),
  and does not restore its files at start;
* ``<digest>.lease``: the session was taken over by the replica the file names (a
  replica that no longer holds a session of its own sends its requests there).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from rnrdp_client import wire
from rnrdp_client.protocol import valid_id, valid_name

log = logging.getLogger("rnrdp_server.state")

FORMAT = "rnrdp-session-state"
VERSION = 1
SUFFIX = ".state"
MAX_RECORD_BYTES = 64 << 20  # a state file larger than this is not a session's (paper size: ~4 KB)
ALIVE_STALE_S = 30.0  # a replica on another host that has not refreshed its announcement for this long is gone
REFRESH_S = 10.0


class StateError(ValueError):
    """A state record that cannot be restored; the message says why."""


def model_fingerprint(policy: Any) -> str:
    """What a state depends on, as a digest: the network's weights, the normalisers and
    the policy's configuration.  A state saved by a server of another checkpoint (or the
    same checkpoint under another sampler) is refused: its buffer means something else."""
    import torch  # here: the record and directory code needs no torch

    h = hashlib.sha256()
    cfg = dataclasses.asdict(policy.cfg) if dataclasses.is_dataclass(policy.cfg) else vars(policy.cfg)
    meta = {k: v for k, v in policy.metadata().items() if isinstance(v, (str, int, float, bool, type(None)))}
    h.update(json.dumps({"cfg": cfg, "meta": meta}, sort_keys=True, default=str).encode())
    for module in (policy.model, policy.obs_normalizer, policy.action_normalizer):
        sd = module.state_dict() if hasattr(module, "state_dict") else {}
        for k in sorted(sd):
            t = sd[k].detach().cpu().contiguous()
            h.update(k.encode())
            h.update(str(t.dtype).encode())
            h.update(t.view(-1).view(dtype=torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def session_record(
    *, session_id: str, owner: str | None, model: str, fingerprint: str, seed: int, step: int, nfe_total: int,
    created_at: float, holder: str, state: dict[str, np.ndarray] | None,
) -> bytes:
    """One session as a msgpack message.  ``state``: the policy state's tensors as numpy
    arrays (``B = 1``; ``None``: a session created but never acted on)."""
    return wire.encode({
        "format": FORMAT, "version": VERSION, "session_id": session_id, "owner": owner, "model": model,
        "fingerprint": fingerprint, "seed": int(seed), "step": int(step), "nfe_total": int(nfe_total),
        "created_at": float(created_at), "holder": holder, "saved_at": time.time(), "state": state,
    })


@dataclasses.dataclass(frozen=True)
class Record:
    """A checked record: everything :meth:`rnrdp_server.engine.Engine.adopt` needs."""

    session_id: str
    owner: str | None
    model: str
    seed: int
    step: int
    nfe_total: int
    created_at: float
    holder: str
    state: dict[str, np.ndarray] | None


_INTS = ("seed", "step", "nfe_total")


def parse_record(data: bytes) -> dict:
    """The record's fields, checked for form only (no model needed); StateError."""
    if len(data) > MAX_RECORD_BYTES:
        raise StateError(f"{len(data)} bytes, more than a session state ({MAX_RECORD_BYTES} at most)")
    try:
        msg = wire.decode(data)
    except wire.WireError as e:
        raise StateError(f"not a state record: {e}") from None
    if not isinstance(msg, dict) or msg.get("format") != FORMAT:
        raise StateError(f"not a state record (format {msg.get('format') if isinstance(msg, dict) else None!r})")
    if msg.get("version") != VERSION:
        raise StateError(f"state record version {msg.get('version')!r}; this server reads version {VERSION}")
    for k in ("session_id", "model", "fingerprint", "holder"):
        if not isinstance(msg.get(k), str):
            raise StateError(f"state record field {k!r} must be a string, got {type(msg.get(k)).__name__}")
    if msg.get("owner") is not None and not isinstance(msg["owner"], str):
        raise StateError("state record field 'owner' must be a string or null")
    # as a create would refuse them: the session table holds valid ids and key names only
    # (the engine's per-act path relies on it, and a '/' would reach into another owner's ids)
    if not valid_id(msg["session_id"]):
        raise StateError(f"state record field 'session_id' {msg['session_id'][:140]!r} is not a valid session id")
    if msg.get("owner") is not None and not valid_name(msg["owner"]):
        raise StateError(f"state record field 'owner' {msg['owner'][:70]!r} is not a valid API key name")
    for k in _INTS:
        if not isinstance(msg.get(k), int) or isinstance(msg.get(k), bool):
            raise StateError(f"state record field {k!r} must be an integer, got {type(msg.get(k)).__name__}")
    if not isinstance(msg.get("created_at"), (int, float)):
        raise StateError("state record field 'created_at' must be a number")
    st = msg.get("state")
    if st is not None and (not isinstance(st, dict) or not all(isinstance(v, np.ndarray) for v in st.values())):
        raise StateError("state record field 'state' must be a map of arrays or null")
    return msg


def check_record(msg: dict, model: str, fingerprint: str, template: dict[str, np.ndarray]) -> Record:
    """``msg`` (:func:`parse_record`) checked against the served ``model``: its
    fingerprint, and every state field's name, dtype and shape against ``template`` (a
    fresh ``B = 1`` state's arrays); StateError naming the first mismatch."""
    if msg["model"] != model:
        raise StateError(f"the state is of model {msg['model']!r}, not {model!r}")
    if msg["fingerprint"] != fingerprint:
        raise StateError(
            f"the state of model {model!r} was saved by a server of other weights or settings "
            f"(fingerprint {msg['fingerprint'][:12]}, this server's {fingerprint[:12]})"
        )
    st = msg["state"]
    if st is not None:
        if set(st) != set(template):
            raise StateError(f"state fields {sorted(st)} differ from the model's {sorted(template)}")
        for k, want in template.items():
            got = st[k]
            if got.dtype != want.dtype or got.shape != want.shape:
                raise StateError(
                    f"state field {k!r} is {got.dtype} {tuple(got.shape)}, the model's is {want.dtype} {tuple(want.shape)}"
                )
            if got.dtype.kind == "f" and not np.isfinite(got).all():
                raise StateError(f"state field {k!r} holds NaN/Inf")
    return Record(
        session_id=msg["session_id"], owner=msg["owner"], model=model, seed=msg["seed"], step=msg["step"],
        nfe_total=msg["nfe_total"], created_at=float(msg["created_at"]), holder=msg["holder"], state=st,
    )


def key_digest(key: str) -> str:
    """The file name stem of a session's table key (ids are safe, keys may hold ``/``)."""
    return hashlib.sha256(key.encode()).hexdigest()[:40]


class StateDir:
    """The state directory of ``rnrdp-serve --state-dir`` (see the module docstring);
    ``replica`` is this server's replica id."""

    def __init__(self, path: str | os.PathLike, replica: str):
        self.path = Path(path)
        self.replica = replica
        self.path.mkdir(parents=True, exist_ok=True)
        if not os.access(self.path, os.W_OK | os.X_OK):
            raise PermissionError(13, "not writable by this user")

    # -- session files --------------------------------------------------------------------
    def file_of(self, key: str) -> Path:
        return self.path / (key_digest(key) + SUFFIX)

    def write(self, key: str, data: bytes) -> Path:
        """Write ``data`` as the session ``key``'s file, atomically (and durably)."""
        final = self.file_of(key)
        self._atomic_write(final, data)
        return final

    def take(self, key: str) -> bytes | None:
        """The file of session ``key``, removed from the directory; ``None`` when there is
        none (or another replica took it first)."""
        return self.take_file(self.file_of(key))

    def take_file(self, p: Path) -> bytes | None:
        """The file ``p``, removed as :meth:`take` does."""
        mine = p.with_name(f"{p.name}.taken-{self.replica}-{os.getpid()}")
        try:
            os.rename(p, mine)  # atomic: of several replicas, exactly one gets the file
        except FileNotFoundError:
            return None
        try:
            with open(mine, "rb") as f:
                return f.read(MAX_RECORD_BYTES + 1)
        finally:
            mine.unlink(missing_ok=True)

    # -- markers --------------------------------------------------------------------------
    def announce(self, state: str | None) -> None:
        """Say that this replica is ``starting``, ``serving`` or ``draining`` (``None``:
        gone), for the replicas sharing the directory."""
        p = self.path / f"{self.replica}.replica"
        if state is None:
            p.unlink(missing_ok=True)
        else:
            self._atomic_write(p, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "state": state}).encode())

    def refresh(self) -> None:
        """Keep this replica's announcement fresh (replicas on other hosts go by its age)."""
        try:
            os.utime(self.path / f"{self.replica}.replica")
        except FileNotFoundError:
            pass

    def alive(self, replica: str) -> str | None:
        """What ``replica`` announced, if its process is alive: on this host its pid is
        checked; on another, the announcement must be younger than ALIVE_STALE_S."""
        p = self.path / f"{replica}.replica"
        try:
            age = time.time() - p.stat().st_mtime
            mark = json.loads(p.read_bytes()[:4096])
        except (FileNotFoundError, ValueError):
            return None
        if not isinstance(mark, dict) or not isinstance(mark.get("state"), str):
            return None
        if mark.get("host") == socket.gethostname() and isinstance(mark.get("pid"), int):
            try:
                os.kill(mark["pid"], 0)
            except ProcessLookupError:
                return None
            except PermissionError:  # alive, another user's
                pass
            return mark["state"]
        return mark["state"] if age < ALIVE_STALE_S else None

    def lease(self, key: str, holder: str | None) -> None:
        """Record that ``holder`` holds session ``key`` (``None``: drop the record)."""
        p = self.path / (key_digest(key) + ".lease")
        if holder is None:
            p.unlink(missing_ok=True)
        else:
            self._atomic_write(p, holder.encode())

    def leased_to(self, key: str) -> str | None:
        try:
            return (self.path / (key_digest(key) + ".lease")).read_text()[:64] or None
        except (FileNotFoundError, UnicodeDecodeError):
            return None

    def _atomic_write(self, final: Path, data: bytes) -> None:
        tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
