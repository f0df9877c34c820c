"""The reply bodies of the session operations, as :mod:`rnrdp_server.schemas` documents them.

Plain dicts, built once and encoded by the transport: ``ActReply`` (:func:`act_reply`),
``SessionInfo`` (:func:`session_summary`, and with ``nfe`` / ``timing`` added the reply of
a create or reset: :func:`primed_reply`, :func:`no_work_reply`), ``DeleteReply``
(:func:`deleted_reply`).  Nothing here decides anything or touches torch; every time is
passed in.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:  # only for annotations: keeps this module free of the session table
    import numpy as np

    from rnrdp_server.sessions import Session

Done = Callable[[int, dict], None]  # (HTTP status, reply body), called exactly once


def timing(queue_s: float, compute_s: float, batch: int) -> dict:
    """``Timing``: seconds in, milliseconds out."""
    return {"queue_ms": queue_s * 1e3, "compute_ms": compute_s * 1e3, "batch": batch}


def act_reply(
    s: "Session", step: int, action: "np.ndarray", nfe: int, queue_s: float, compute_s: float, batch: int
) -> dict:
    """``ActReply``: ``action`` is the session's ``(C_a,)`` row, sent as it is (uncopied)."""
    r = s.runner
    return {
        "session_id": s.id,
        "model": r.name,
        "replica_id": r.cfg.replica_id,
        "action": action,
        "step": step,
        "nfe": nfe,
        "timing": {"queue_ms": queue_s * 1e3, "compute_ms": compute_s * 1e3, "batch": batch},  # timing(), unrolled: per act
    }


def session_summary(s: "Session") -> dict:
    """``SessionInfo``: where the session stands; its phase and counters come from the
    policy (:meth:`rnrdp.policy.Policy.phase` / :meth:`~rnrdp.policy.Policy.progress`)."""
    st, pol = s.state, s.runner.model.policy
    if st is None:
        phase, extra = "fresh", {}
    else:
        phase, extra = pol.phase(st)[0], pol.progress(st)[0]
    return {
        "session_id": s.id,
        "model": s.runner.name,
        "seed": s.seed,
        "step": s.step,
        "nfe_total": s.nfe_total,
        "phase": phase,
        "busy": s.busy,
        "created_at": s.created_at,
        "idle_s": round(time.monotonic() - s.last_used, 6),
        "state_bytes": int(st.nbytes()) if st is not None else 0,
        "obs_horizon": pol.cfg.obs_horizon,
        "replica_id": s.runner.cfg.replica_id,
        **extra,
    }


def primed_reply(s: "Session", nfe: int, queue_s: float, compute_s: float, batch: int) -> dict:
    """The reply of a create / reset that ran the session's first observation."""
    body = session_summary(s)
    body.update(nfe=nfe, timing=timing(queue_s, compute_s, batch))
    return body


def no_work_reply(s: "Session") -> dict:
    """The reply of a create / reset that needed no forward."""
    return primed_reply(s, 0, 0.0, 0.0, 0)


def deleted_reply(s: "Session", replica_id: str) -> dict:
    """``DeleteReply``."""
    return {"session_id": s.id, "model": s.runner.name, "deleted": True, "step": s.step, "replica_id": replica_id}


def with_status(done: Done, ok_status: int) -> Done:
    """``done`` answering ``ok_status`` instead of 200 (a create's 201)."""

    def wrapped(status: int, body: dict) -> None:
        done(ok_status if status == 200 else status, body)

    return wrapped
