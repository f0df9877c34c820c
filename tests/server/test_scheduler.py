"""The pure scheduler on a fake clock: batching window, think times, who rides, inline, idle."""

from __future__ import annotations

import pytest

from rnrdp_server.scheduler import STARVE_S, Job, Scheduler


class FakeSession:
    """What the scheduler reads of a session (the real one carries torch state too)."""

    def __init__(self, key: str):
        self.key = key
        self.t_done: float | None = None
        self.think: float | None = None


def _job(s: FakeSession, t: float, kind: str = "act", remaining: int = 1) -> Job:
    return Job(kind, s, None, lambda st, body: None, t_submit=t, remaining=remaining)


def _arrive(sch: Scheduler, s: FakeSession, t: float, **kw) -> Job:
    j = _job(s, t, **kw)
    sch.arrive(j)
    sch.enqueue(j)
    return j


def _answer(sch: Scheduler, jobs: list[Job], t: float) -> None:
    for j in jobs:
        sch.answered(j, t)


def test_wait_is_the_larger_of_the_floor_and_a_fraction_of_the_forward():
    sch = Scheduler(max_batch=8, max_wait_s=0.002, max_wait_frac=0.15)
    assert sch.wait_s() == pytest.approx(0.002)
    sch.forwarded(0.100)  # a long forward: waiting 15 ms to fill it is worth it
    assert sch.wait_s() == pytest.approx(0.015)
    sch.forwarded(0.001)
    assert sch.wait_s() == pytest.approx(0.002)


def test_think_time_is_an_ema_of_reply_to_next_request_capped_at_a_second():
    sch = Scheduler(max_batch=8, max_wait_s=0.002, max_wait_frac=0.0)
    s = FakeSession("a")
    j = _arrive(sch, s, 0.0)
    assert s.think is None and j.seq == 1
    _answer(sch, sch.take(), 1.0)
    assert sch.recent == {"a": s} and s.t_done == 1.0
    j = _arrive(sch, s, 1.010)
    assert s.think == pytest.approx(0.010) and j.seq == 2 and "a" not in sch.recent
    _answer(sch, sch.take(), 2.0)
    _arrive(sch, s, 2.020)
    ema = 0.7 * 0.010 + 0.3 * 0.020
    assert s.think == pytest.approx(ema)
    _answer(sch, sch.take(), 3.0)
    _arrive(sch, s, 9.0)  # a long pause counts as one second, not six
    assert s.think == pytest.approx(0.7 * ema + 0.3 * 1.0)


def test_a_lone_session_never_opens_a_window_it_would_wait_in():
    """One session, answered at t=1 with think 10 ms: when its next act comes, nobody else
    is expected, so the worker does not wait and the act may run inline."""
    sch = Scheduler(max_batch=8, max_wait_s=0.005, max_wait_frac=0.0)
    s = FakeSession("solo")
    s.think = 0.010
    j = _arrive(sch, s, 1.010)
    assert "solo" not in sch.recent  # it is back: no one to wait for
    deadline = sch.open_window(1.010)
    assert deadline == pytest.approx(1.015)
    assert not sch.keep_waiting(1.010, deadline)
    assert sch.take() == [j] and sch.open == 1


def test_the_window_waits_for_a_session_predicted_back_and_stops_at_the_deadline():
    sch = Scheduler(max_batch=8, max_wait_s=0.005, max_wait_frac=0.0)
    a, b = FakeSession("a"), FakeSession("b")
    for s in (a, b):
        s.think = 0.010
    _arrive(sch, a, 0.0)
    _arrive(sch, b, 0.0)
    _answer(sch, sch.take(), 1.000)
    assert set(sch.recent) == {"a", "b"}
    _arrive(sch, a, 1.010)  # a is back; b is expected at 1.010 too
    deadline = sch.open_window(1.010)
    assert deadline == pytest.approx(1.015)
    assert sch.keep_waiting(1.011, deadline)  # b predicted back before the deadline
    assert not sch.keep_waiting(1.015, deadline)  # the window is over, whoever is missing
    _arrive(sch, b, 1.012)
    assert not sch.keep_waiting(1.012, deadline)  # nobody else is expected
    assert [j.session.key for j in sch.take()] == ["a", "b"]


def test_the_window_lasts_one_wait_and_never_starts_before_the_oldest_job():
    sch = Scheduler(max_batch=8, max_wait_s=0.005, max_wait_frac=0.0)
    _arrive(sch, FakeSession("a"), 1.000)
    assert sch.open_window(1.003) == pytest.approx(1.008)
    assert sch.busy
    sch = Scheduler(max_batch=8, max_wait_s=0.005, max_wait_frac=0.0)
    _arrive(sch, FakeSession("a"), 1.004)  # stamped on another thread a hair after the worker's now
    assert sch.open_window(1.003) == pytest.approx(1.009)
    sch2 = Scheduler(max_batch=8, max_wait_s=0.0, max_wait_frac=0.0)
    _arrive(sch2, FakeSession("a"), 1.000)
    assert sch2.open_window(1.003) is None  # no wait configured: no window


def test_a_full_batch_stops_the_wait():
    sch = Scheduler(max_batch=3, max_wait_s=0.005, max_wait_frac=0.0)
    ss = [FakeSession(f"s{i}") for i in range(5)]
    for s in ss:
        s.think = 0.010
        _arrive(sch, s, 0.0)
    _answer(sch, sch.take(), 1.0)
    for s in ss[:2]:
        _arrive(sch, s, 1.010)
    deadline = sch.open_window(1.010)
    assert sch.keep_waiting(1.011, deadline)  # 2 of 3 and three more are expected
    _arrive(sch, ss[2], 1.011)
    assert not sch.keep_waiting(1.011, deadline)  # max_batch reached


def test_late_sessions_are_not_waited_for_and_quiet_ones_are_forgotten():
    sch = Scheduler(max_batch=8, max_wait_s=0.005, max_wait_frac=0.0)
    late, quiet = FakeSession("late"), FakeSession("quiet")
    late.think = quiet.think = 0.010
    late.t_done = 0.990  # expected at 1.000, i.e. overdue by more than the 5 ms slack at 1.006
    quiet.t_done = 0.900  # overdue by more than 2 * think + slack: gone quiet
    sch.recent = {"late": late, "quiet": quiet}
    assert not sch.coming_soon(1.006, 1.011)
    assert set(sch.recent) == {"late"}
    assert sch.coming_soon(1.003, 1.008)  # still within the slack: worth waiting for


def test_max_batch_and_starvation_order():
    """Over max_batch: one-NFE acts first, then the rest oldest first; a job older than
    STARVE_S rides regardless of how many forwards it still needs."""
    sch = Scheduler(max_batch=3, max_wait_s=0.0, max_wait_frac=0.0)
    t = 10.0
    ladder_old = _job(FakeSession("ladder_old"), t - STARVE_S - 0.01, kind="prime", remaining=7)
    ladder_new = _job(FakeSession("ladder_new"), t - 0.1, kind="act", remaining=8)
    acts = [_job(FakeSession(f"act{i}"), t - 0.05, remaining=1) for i in range(3)]
    inflight = [ladder_new, ladder_old, *acts]
    for i, j in enumerate(inflight):
        j.seq = i + 1
    riding, waiting = sch.pick(inflight, t)
    assert len(riding) == 3
    # the starving ladder rides (it is served regardless, and older than the acts), the
    # fresh ladder waits behind the one-NFE acts
    assert ladder_old in riding and ladder_new in waiting
    assert [j.session.key for j in riding] == ["ladder_old", "act0", "act1"]
    assert [j.session.key for j in waiting] == ["act2", "ladder_new"]
    # later, the fresh ladder starves too and overtakes newer acts
    riding, _ = sch.pick([ladder_new, *acts], t + STARVE_S)
    assert riding[0] is ladder_new


def test_no_reordering_at_or_under_max_batch():
    sch = Scheduler(max_batch=4, max_wait_s=0.0, max_wait_frac=0.0)
    jobs = [_job(FakeSession(f"s{i}"), 0.0, remaining=r) for i, r in enumerate([8, 1, 5, 1])]
    riding, waiting = sch.pick(jobs, 0.1)
    assert riding is jobs and waiting == []


def test_take_caps_at_four_batches_and_counts_open_jobs():
    sch = Scheduler(max_batch=2, max_wait_s=0.0, max_wait_frac=0.0)
    for i in range(11):
        _arrive(sch, FakeSession(f"s{i}"), 0.0)
    first = sch.take()
    assert len(first) == 8 and sch.open == 8 and len(sch.pending) == 3
    assert all(j.by_worker for j in first)
    assert [j.seq for j in first] == list(range(1, 9))


def test_idle_from_the_last_answer_and_inline_only_when_nobody_is_expected():
    sch = Scheduler(max_batch=8, max_wait_s=0.005, max_wait_frac=0.0)
    a, b = FakeSession("a"), FakeSession("b")
    a.think = b.think = 0.010
    _arrive(sch, a, 0.0)
    _arrive(sch, b, 0.0)
    sch.open_window(0.0)
    ja, jb = sch.take()
    assert not sch.idle()
    sch.answered(ja, 1.0)
    assert not sch.idle()  # b is still open
    sch.answered(jb, 1.0)
    assert sch.idle() and sch.open == 0  # idle before the worker is back waiting
    # a's next act: b is expected back at 1.010, within the wait: queue, do not run inline
    ja2 = _job(a, 1.010)
    sch.arrive(ja2)
    assert not sch.claim_inline(1.010)
    # once b went quiet, a runs inline and holds the model until it is done
    assert sch.claim_inline(1.100) and sch.inline and not sch.idle()
    assert not sch.has_work() and not sch.claim_inline(1.100)
    sch.enqueue(_job(b, 1.101))
    assert not sch.has_work()  # the worker leaves the model to the inline run
    sch.inline_done()
    assert sch.has_work()


def test_a_failure_frees_the_worker_but_predicts_no_return():
    sch = Scheduler(max_batch=8, max_wait_s=0.005, max_wait_frac=0.0)
    s = FakeSession("a")
    _arrive(sch, s, 0.0)
    sch.open_window(0.0)
    (j,) = sch.take()
    sch.answered(j, None)
    assert sch.idle() and "a" not in sch.recent and s.t_done is None
    sch.answered(j, None)  # answering twice does not count the worker's jobs twice
    assert sch.open == 0
