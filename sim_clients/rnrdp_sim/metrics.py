"""Per-step records, per-episode summaries and run summaries (pure numpy, no simulator)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

PERCENTILES = (50, 95, 99)


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion; ``(0, 1)`` when ``n == 0``."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def latency_stats(values: Iterable[float]) -> dict[str, float | None]:
    """p50 / p95 / p99 / max / mean of a latency sample (ms); ``None`` fields when empty."""
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if a.size == 0:
        return {"p50": None, "p95": None, "p99": None, "max": None, "mean": None, "n": 0}
    out: dict[str, float | None] = {f"p{q}": float(np.percentile(a, q)) for q in PERCENTILES}
    out["max"] = float(a.max())
    out["mean"] = float(a.mean())
    out["n"] = int(a.size)
    return out


@dataclass
class StepRecord:
    """One control tick.

    ``rtt_ms`` etc. describe the reply applied at this tick; they are ``None`` on a tick
    where no fresh reply was there (real-time mode) and the previous action was held.
    """

    t: int
    rtt_ms: float | None
    queue_ms: float | None
    compute_ms: float | None
    nfe: float | None
    deadline_met: bool
    held: bool = False  # real-time: previous action applied again
    reward: float = 0.0
    success: bool = False
    stale_ticks: int = 0  # real-time: ticks between the obs a reply answered and its use
    server_ms: float | None = None  # the server's own time for the request (receive to reply)
    batch: float | None = None  # sessions in the server's forward that answered this act
    warmup: bool = False  # the first act when the clock starts on its reply: not judged against the deadline


@dataclass
class EpisodeResult:
    index: int
    seed: int
    session: int
    success: bool
    ret: float
    length: int
    terminated: bool
    steps: list[StepRecord] = field(default_factory=list)
    warmup_ms: float | None = None  # session reset + laddering on the first obs, before the clock starts
    warmup_nfe: float | None = None
    first_action_ms: float | None = None  # round trip of the episode's first act
    requests: int = 0
    late_replies: int = 0  # real-time: replies that arrived after their tick
    tick_overruns: int = 0  # real-time: ticks the client itself could not keep (env step too slow)
    superseded: int = 0  # real-time, several acts in flight: replies a newer one delivered in the same tick replaced
    session_id: str | None = None
    error: str | None = None

    @property
    def rtts(self) -> list[float]:
        """Round trips of the replies applied on the control clock (the warm-up reply excluded)."""
        return [s.rtt_ms for s in self.steps if s.rtt_ms is not None and not s.warmup]

    @property
    def judged(self) -> int:
        """Ticks judged against the deadline (every tick but the warm-up one)."""
        return sum(1 for s in self.steps if not s.warmup)

    @property
    def misses(self) -> int:
        return sum(1 for s in self.steps if not s.deadline_met and not s.warmup)

    @property
    def held(self) -> int:
        return sum(1 for s in self.steps if s.held)

    def summary(self) -> dict[str, Any]:
        nfes = [s.nfe for s in self.steps if s.nfe is not None]
        return {
            "index": self.index,
            "seed": self.seed,
            "session": self.session,
            "session_id": self.session_id,
            "success": self.success,
            "return": self.ret,
            "length": self.length,
            "terminated": self.terminated,
            "requests": self.requests,
            "deadline_misses": self.misses,
            "deadline_miss_rate": self.misses / self.judged if self.judged else 0.0,
            "held_actions": self.held,
            "late_replies": self.late_replies,
            "tick_overruns": self.tick_overruns,
            "warmup_ms": self.warmup_ms,
            "warmup_nfe": self.warmup_nfe,
            "first_action_ms": self.first_action_ms,
            "nfe_per_action": float(np.mean(nfes)) if nfes else None,
            "latency_ms": latency_stats(self.rtts),
            "error": self.error,
        }

    def timeline(self) -> dict[str, list]:
        """Per-step series, one entry per tick (``None`` where an action was held)."""
        return {
            "t": [s.t for s in self.steps],
            "rtt_ms": [s.rtt_ms for s in self.steps],
            "queue_ms": [s.queue_ms for s in self.steps],
            "compute_ms": [s.compute_ms for s in self.steps],
            "nfe": [s.nfe for s in self.steps],
            "batch": [s.batch for s in self.steps],
            "held": [s.held for s in self.steps],
            "deadline_met": [s.deadline_met for s in self.steps],
            "warmup": [s.warmup for s in self.steps],
        }

    def to_dict(self) -> dict[str, Any]:
        d = self.summary()
        d["steps"] = [asdict(s) for s in self.steps]
        return d


def summarize(episodes: Sequence[EpisodeResult], deadline_ms: float) -> dict[str, Any]:
    """Run-level numbers: success with Wilson CI, return, latency, deadline misses, NFEs."""
    n = len(episodes)
    k = sum(1 for e in episodes if e.success)
    lo, hi = wilson_interval(k, n)
    rets = np.asarray([e.ret for e in episodes], dtype=np.float64)
    lens = np.asarray([e.length for e in episodes], dtype=np.float64)
    all_steps = [s for e in episodes for s in e.steps]
    steps = [s for s in all_steps if not s.warmup]
    ticks = len(steps)
    misses = sum(1 for s in steps if not s.deadline_met)
    held = sum(1 for s in steps if s.held)
    all_nfes = [s.nfe for s in all_steps if s.nfe is not None]
    batches = [s.batch for s in all_steps if s.batch]
    warm_nfe = sum(e.warmup_nfe or 0 for e in episodes)
    sessions: dict[int, list[float]] = {}
    for e in episodes:
        sessions.setdefault(e.session, []).extend(e.rtts)
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "success_ci95": [lo, hi],
        "return_mean": float(rets.mean()) if n else None,
        "return_std": float(rets.std()) if n else None,
        "length_mean": float(lens.mean()) if n else None,
        "steps": len(all_steps),
        "judged_steps": ticks,
        "requests": sum(e.requests for e in episodes),
        "deadline_ms": deadline_ms,
        "deadline_misses": misses,
        "deadline_miss_rate": misses / ticks if ticks else 0.0,
        "held_actions": held,
        "late_replies": sum(e.late_replies for e in episodes),
        "tick_overruns": sum(e.tick_overruns for e in episodes),
        # NFEs of the acts (RNR-DP's one-off laddering, done by the warm-up reset, excluded) ...
        "nfe_per_action": float(np.mean(all_nfes)) if all_nfes else None,
        # ... and counting every network evaluation the episodes cost.
        "nfe_per_action_incl_warmup": (float((sum(all_nfes) + warm_nfe) / len(all_nfes)) if all_nfes else None),
        "latency_ms": latency_stats(r for e in episodes for r in e.rtts),
        # Server batch sizes of the acts that ran a forward (> 1: sessions shared one).
        "batch_mean": float(np.mean(batches)) if batches else None,
        "batch_max": float(max(batches)) if batches else None,
        "queue_ms": latency_stats(s.queue_ms for s in steps if s.queue_ms is not None),
        "server_ms": latency_stats(s.server_ms for s in steps if s.server_ms is not None),
        # Round trip minus the server's own time: what the transport and client add.
        "transport_ms": latency_stats(
            s.rtt_ms - s.server_ms for s in steps if s.rtt_ms is not None and s.server_ms is not None
        ),
        "compute_ms": latency_stats(s.compute_ms for s in steps if s.compute_ms is not None),
        "warmup_ms": latency_stats(e.warmup_ms for e in episodes if e.warmup_ms is not None),
        "first_action_ms": latency_stats(e.first_action_ms for e in episodes if e.first_action_ms is not None),
        "per_session_latency_ms": {str(s): latency_stats(v) for s, v in sorted(sessions.items())},
        "errors": [e.error for e in episodes if e.error],
    }
