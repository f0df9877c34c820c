"""Episode loops: lock-step (the sim waits for the policy) and real-time (it does not).

Both loops take an env (:class:`rnrdp_sim.envs.SimEnv`) and a policy client with the
``rnrdp_client.PolicyClient`` shape: ``act(obs) -> action``, ``last_timing``,
``reset(seed=, first_obs=)`` and ``close()``.

Each episode starts with a warm-up before the control clock runs, as a robot waits for
its policy before it moves: ``reset(seed=episode seed, first_obs=obs0)`` gives the
session a fresh buffer and, for RNR-DP, ladders it on the first observation (``f - 1``
NFEs, reported as ``warmup_ms`` / ``warmup_nfe``).  Every act after that is judged
against the deadline -- Diffusion Policy's first chunk included, since it is the same
cost as every later re-plan.  In real-time mode the clock starts when the first act's
reply arrives, so that one act is not judged.  A client without ``reset`` falls back to
treating the first act as the warm-up.

A real-time run may add a fixed latency to every reply (``added_latency_ms``), as a network
hop would: the control loop sees a reply that long after it arrived, and its recorded round
trip includes it.  The warm-up reset is not delayed (the clock is not running yet).
"""

from __future__ import annotations

import collections
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from rnrdp_sim.envs import SimEnv
from rnrdp_sim.metrics import EpisodeResult, StepRecord


class Client(Protocol):  # the part of rnrdp_client.PolicyClient the loops use
    last_timing: dict

    def act(self, obs: np.ndarray) -> np.ndarray: ...

    def close(self) -> None: ...


ClientFactory = Callable[[int, int], Client]  # (session index, first episode's seed) -> a session


class RunAborted(RuntimeError):
    """An episode could not go on (server gone, timeout, bad reply); the message says why."""


def _timing(client: Client) -> dict[str, Any]:
    t = getattr(client, "last_timing", None)
    return t if isinstance(t, dict) else {}


def _f(x: Any) -> float | None:
    try:
        return None if x is None else float(x)
    except (TypeError, ValueError):
        return None


def _check_action(a: Any, dim: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32).reshape(-1)
    if a.shape != (dim,):
        raise RunAborted(f"the server returned an action of shape {a.shape}, the env takes ({dim},)")
    if not np.all(np.isfinite(a)):
        raise RunAborted("the server returned a non-finite action")
    return a


def _timed_act(client: Client, obs: np.ndarray) -> tuple[np.ndarray, float, dict[str, Any]]:
    t0 = time.perf_counter()
    a = client.act(obs)
    rtt = (time.perf_counter() - t0) * 1e3
    return a, rtt, dict(_timing(client))


def _warm_up(client: Client, res: EpisodeResult, obs: np.ndarray) -> bool:
    """Reset the session to the episode's seed and ladder it on ``obs``; False if the client cannot."""
    reset = getattr(client, "reset", None)
    if reset is None:
        return False
    t0 = time.perf_counter()
    try:
        info = reset(seed=res.seed, first_obs=obs)
    except TypeError:  # a reset() without these arguments
        return False
    res.warmup_ms = (time.perf_counter() - t0) * 1e3
    if isinstance(info, dict):
        res.warmup_nfe = _f(info.get("nfe"))
    return True


# ---------------------------------------------------------------------------- lock-step


def run_episode_sync(
    env: SimEnv,
    client: Client,
    *,
    index: int,
    seed: int,
    session: int,
    max_steps: int,
    deadline_ms: float,
    stop: threading.Event | None = None,
) -> EpisodeResult:
    """Send the newest obs, wait for its action, apply it; the sim waits for the policy."""
    obs = env.reset(seed)
    res = EpisodeResult(index=index, seed=seed, session=session, success=False, ret=0.0, length=0, terminated=False)
    warmed = _warm_up(client, res, obs)
    res.session_id = getattr(client, "session_id", None)  # after the warm-up: a server-named id exists from there
    for t in range(max_steps):
        if stop is not None and stop.is_set():
            break
        a, rtt, tm = _timed_act(client, obs)
        a = _check_action(a, env.action_dim)
        res.requests += 1
        warm = t == 0 and not warmed
        if t == 0:
            res.first_action_ms = rtt
        out = env.step(a)
        res.ret += out.reward
        res.success = res.success or out.success
        res.steps.append(
            StepRecord(
                t=t,
                rtt_ms=rtt,
                queue_ms=_f(tm.get("queue_ms")),
                compute_ms=_f(tm.get("compute_ms")),
                nfe=_f(tm.get("nfe")),
                batch=_f(tm.get("batch")),
                server_ms=_f(tm.get("server_ms")),
                deadline_met=warm or rtt <= deadline_ms,
                reward=out.reward,
                success=out.success,
                warmup=warm,
            )
        )
        res.length = t + 1
        obs = out.obs
        if out.terminated or out.truncated:
            res.terminated = out.terminated
            break
    return res


# ---------------------------------------------------------------------------- real-time


@dataclass
class _Reply:
    tick: int  # the tick whose obs this answers
    action: np.ndarray | None
    rtt_ms: float
    timing: dict[str, Any]
    arrived: float  # perf_counter
    error: BaseException | None = None


def check_added_latency(ms: float) -> float:
    """``ms`` as a float, or a ValueError naming it (negative, NaN or infinite)."""
    v = float(ms)
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"added latency must be a finite number of ms >= 0, got {ms!r}")
    return v


class _InFlight:
    """Background threads holding requests in flight to the server: one per client, each
    with at most one request.

    ``delay_s``: each reply is handed to the control loop that long after it arrived.  The
    thread itself waits: nothing else is sent on its client meanwhile, so a held-back reply
    is exactly a slower downlink.  With one client, one request is in flight at a time; with
    ``k`` clients of the same session, up to ``k`` (the server queues them in order:
    ``rnrdp-serve --acts-in-flight``).
    """

    def __init__(self, clients: Sequence[Client], delay_s: float = 0.0):
        self.clients = list(clients)
        self.delay_s = delay_s
        k = len(self.clients)
        self._req: queue.Queue = queue.Queue(maxsize=k)
        self._rep: queue.Queue = queue.Queue(maxsize=k)
        self.inflight = 0
        self._threads = [threading.Thread(target=self._loop, args=(c,), name="rnrdp-inflight", daemon=True)
                         for c in self.clients]
        for th in self._threads:
            th.start()

    @property
    def busy(self) -> bool:
        return self.inflight > 0

    @property
    def full(self) -> bool:
        return self.inflight >= len(self.clients)

    def _loop(self, client: Client) -> None:
        while True:
            item = self._req.get()
            if item is None:
                return
            tick, obs = item
            try:
                a, rtt, tm = _timed_act(client, obs)
                err = None
            except BaseException as e:  # noqa: BLE001 - handed to the control loop
                a, rtt, tm, err = None, 0.0, {}, e
            arrived = time.perf_counter()
            if self.delay_s:
                _sleep_until(arrived + self.delay_s)
                delivered = time.perf_counter()
                rtt += (delivered - arrived) * 1e3  # the round trip as the control loop sees it
                arrived = delivered
            self._rep.put(_Reply(tick, a, rtt, tm, arrived, err))

    def submit(self, tick: int, obs: np.ndarray) -> None:
        assert not self.full
        self.inflight += 1
        self._req.put((tick, obs))

    def poll(self, timeout: float | None = 0.0) -> tuple[_Reply | None, int]:
        """The newest reply delivered (waiting up to ``timeout`` for one) and how many older
        ones it supersedes (delivered in the same tick, never applied)."""
        got: list[_Reply] = []
        if self.busy:
            try:
                got.append(self._rep.get(timeout=timeout) if timeout else self._rep.get_nowait())
                while True:
                    got.append(self._rep.get_nowait())
            except queue.Empty:
                pass
        self.inflight -= len(got)
        if not got:
            return None, 0
        err = next((r for r in got if r.error is not None), None)
        return (err or max(got, key=lambda r: r.tick)), len(got) - 1

    def close(self, wait_s: float) -> None:
        deadline = time.perf_counter() + wait_s
        while self.busy and time.perf_counter() < deadline:  # let the last replies land: clients idle
            self.poll(timeout=max(0.01, deadline - time.perf_counter()))
        for _ in self._threads:
            self._req.put(None)
        for th in self._threads:
            th.join(timeout=wait_s)


def _sleep_until(deadline: float) -> None:
    # Coarse sleep, then a short spin: time.sleep alone overshoots by up to a millisecond.
    while True:
        left = deadline - time.perf_counter()
        if left <= 0:
            return
        if left > 0.0015:
            time.sleep(left - 0.001)
        else:
            time.sleep(0)


def run_episode_realtime(
    env: SimEnv,
    client: Client,
    *,
    index: int,
    seed: int,
    session: int,
    max_steps: int,
    rate_hz: float,
    timeout_s: float = 10.0,
    stop: threading.Event | None = None,
    added_latency_ms: float = 0.0,
    companions: Sequence[Client] = (),
) -> EpisodeResult:
    """The world does not wait: the env is stepped every ``1/rate_hz`` s of wall clock.

    At each tick, if the reply to the request in flight has arrived its action is applied
    (and the newest obs is sent); otherwise the previous action is applied again and the
    tick counts as a deadline miss.  One request is in flight at a time, always carrying
    the newest observation.  ``added_latency_ms``: every reply arrives that much later
    (see the module docstring); the wait for a reply is extended by as much.

    ``companions``: more clients, each its own connection, which act on ``client``'s
    session (their ``session_id`` and ``seed`` are set here): every tick then sends its
    observation while fewer than ``1 + len(companions)`` requests are in flight, without
    waiting for the replies before it, and applies the newest reply delivered (a server
    with ``--acts-in-flight`` at least as many answers them in order).  A round trip longer
    than the period then costs each action its age, not the control rate.
    """
    delay_s = check_added_latency(added_latency_ms) / 1e3
    timeout_s = timeout_s + delay_s
    period = 1.0 / float(rate_hz)
    obs = env.reset(seed)
    res = EpisodeResult(index=index, seed=seed, session=session, success=False, ret=0.0, length=0, terminated=False)
    _warm_up(client, res, obs)
    res.session_id = getattr(client, "session_id", None)
    for c in companions:
        c.session_id, c.seed = res.session_id, seed
    fl = _InFlight([client, *companions], delay_s)
    sent: collections.deque = collections.deque()  # when each request in flight was sent, oldest first
    try:
        # The robot waits for its first action before the clock starts.
        fl.submit(0, obs)
        first, _ = fl.poll(timeout=timeout_s)
        if first is None:
            raise RunAborted(f"no first action within {timeout_s:g} s")
        if first.error is not None:
            raise first.error
        action = _check_action(first.action, env.action_dim)
        res.requests += 1
        res.first_action_ms = first.rtt_ms
        pending: _Reply | None = first
        next_tick = time.perf_counter()
        for t in range(max_steps):
            if stop is not None and stop.is_set():
                break
            if t > 0:
                next_tick += period
                now = time.perf_counter()
                if now > next_tick + 0.2 * period:
                    res.tick_overruns += 1  # the client could not keep the clock; re-anchor it
                    next_tick = now
                else:
                    _sleep_until(next_tick)
                pending, superseded = fl.poll()
                for _ in range(superseded + (pending is not None)):
                    sent.popleft()
                res.superseded += superseded
                if pending is None and sent and time.perf_counter() - sent[0] > timeout_s:
                    raise RunAborted(f"no reply from the server within {timeout_s:g} s")
            held = pending is None
            stale = 0
            if pending is not None:
                if pending.error is not None:
                    raise pending.error
                action = _check_action(pending.action, env.action_dim)
                stale = t - pending.tick  # 0: answered the obs of the tick just before
                if stale > 0:
                    res.late_replies += 1
            out = env.step(action)
            res.ret += out.reward
            res.success = res.success or out.success
            res.steps.append(
                StepRecord(
                    t=t,
                    rtt_ms=None if held else pending.rtt_ms,
                    queue_ms=None if held else _f(pending.timing.get("queue_ms")),
                    compute_ms=None if held else _f(pending.timing.get("compute_ms")),
                    nfe=None if held else _f(pending.timing.get("nfe")),
                    batch=None if held else _f(pending.timing.get("batch")),
                    server_ms=None if held else _f(pending.timing.get("server_ms")),
                    deadline_met=not held,
                    held=held,
                    reward=out.reward,
                    success=out.success,
                    stale_ticks=max(stale, 0),
                    warmup=t == 0,
                )
            )
            res.length = t + 1
            obs = out.obs
            if out.terminated or out.truncated:
                res.terminated = out.terminated
                break
            if not fl.full:
                fl.submit(t + 1, obs)  # answers the obs the next tick's action should act on
                res.requests += 1
                sent.append(time.perf_counter())
    finally:
        fl.close(wait_s=min(timeout_s, 5.0))
    return res


# ---------------------------------------------------------------------------- many episodes


@dataclass
class RunSpec:
    episodes: int
    seed: int
    max_steps: int
    sessions: int = 1
    realtime: bool = False
    rate_hz: float = 100.0
    deadline_ms: float = 10.0
    timeout_s: float = 10.0
    added_latency_ms: float = 0.0  # real-time: every reply delivered this much later
    acts_in_flight: int = 1  # real-time: requests a session may have in flight (rnrdp-serve --acts-in-flight)


def run_episodes(
    make_env: Callable[[], SimEnv],
    make_client: ClientFactory,
    spec: RunSpec,
    *,
    envs: Sequence[SimEnv] | None = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """``spec.episodes`` episodes over ``spec.sessions`` concurrent sessions (one thread,
    one env and one server session each; a session is reset between its episodes).
    Episode ``i`` uses seed ``spec.seed + i`` for both the env and its policy session, so
    a run is reproducible whatever the concurrency.  Results come back in episode order.
    """
    n_workers = max(1, min(spec.sessions, spec.episodes))
    own = envs is None
    # Envs are made up front, one after the other: simulators are not all safe to build
    # concurrently, and the build time should not eat into the first episode.
    pool = list(envs) if envs is not None else [make_env() for _ in range(n_workers)]
    if len(pool) < n_workers:
        raise ValueError(f"need {n_workers} envs, got {len(pool)}")
    todo: queue.Queue = queue.Queue()
    for i in range(spec.episodes):
        todo.put(i)
    results: dict[int, EpisodeResult] = {}
    errors: list[BaseException] = []
    stop = threading.Event()
    lock = threading.Lock()

    def worker(w: int) -> None:
        env = pool[w]
        client = None
        companions: list = []
        try:
            while not stop.is_set():
                try:
                    i = todo.get_nowait()
                except queue.Empty:
                    return
                seed = spec.seed + i
                if client is not None and getattr(client, "reset", None) is None:
                    client.close()  # cannot be re-seeded: one session per episode instead
                    client = None
                if client is None:
                    client = make_client(w, seed)
                while spec.realtime and len(companions) < spec.acts_in_flight - 1:
                    companions.append(make_client(w, seed))  # more connections to the same session
                    if hasattr(companions[-1], "delete_on_close"):
                        companions[-1].delete_on_close = False  # the session is the first client's
                if spec.realtime:
                    r = run_episode_realtime(
                        env, client, index=i, seed=seed, session=w, max_steps=spec.max_steps,
                        rate_hz=spec.rate_hz, timeout_s=spec.timeout_s, stop=stop,
                        added_latency_ms=spec.added_latency_ms, companions=companions,
                    )
                else:
                    r = run_episode_sync(
                        env, client, index=i, seed=seed, session=w, max_steps=spec.max_steps,
                        deadline_ms=spec.deadline_ms, stop=stop,
                    )
                with lock:
                    results[i] = r
                if on_episode is not None:
                    on_episode(r)
        except BaseException as e:  # noqa: BLE001 - stop the run, report in the main thread
            with lock:
                errors.append(e)
            stop.set()
        finally:
            for c in [*companions, client]:
                if c is not None:
                    try:
                        c.close()
                    except Exception:  # noqa: BLE001
                        pass

    try:
        if n_workers == 1:
            worker(0)
        else:
            threads = [threading.Thread(target=worker, args=(w,), name=f"rnrdp-session-{w}") for w in range(n_workers)]
            for th in threads:
                th.start()
            try:
                for th in threads:
                    while th.is_alive():
                        th.join(timeout=0.2)
            except KeyboardInterrupt:
                stop.set()
                raise
    finally:
        if own:
            for env in pool:
                try:
                    env.close()
                except Exception:  # noqa: BLE001
                    pass
    if errors:
        e = errors[0]
        if isinstance(e, (RunAborted, KeyboardInterrupt)):
            raise e
        raise RunAborted(f"{type(e).__name__}: {e}") from e
    return [results[i] for i in sorted(results)]
