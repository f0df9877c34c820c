"""How served models execute: DP ``async`` / ``rtc`` and RNR-DP ``lookahead`` delay settings,
and RNR-DP ``pipelined``.

The policies (:mod:`rnrdp.dp_async`, :mod:`rnrdp.relay_lookahead`, :mod:`rnrdp.relay_pipelined`)
count the delay ``d`` in acts.  Here it is set once per served model at start:

* ``--delay-steps N`` (or its old name ``--dp-delay-steps``): as given;
* otherwise (``auto``) from a chunk's measured time at batch ``--expected-sessions`` (the
  sessions whose chunks start together and share a batch), the ``--forward-delay-ms``
  knob for each of its NFEs, and the client's ``--expected-latency-ms``, over the task's
  control period, plus ``--delay-slack-steps S`` periods of slack: ``d = ceil((chunk + NFE *
  forward_delay + latency) / period) + S``, clamped to the chunk's bounds (the RTC paper counts
  ``d`` the same way, without the slack: served, a chunk's forwards share each engine cycle
  with other sessions' acts, and on RollBall a switch with no slack waited in one act of
  five); for RNR-DP ``lookahead``,
  from one relay step's measured time instead, ``d = floor((step + forward_delay + latency) /
  period)`` (a reply inside the period is on time), at most the buffer's last slot ``f - 1``;
  for ``pipelined-lookahead``, ``d = floor((max(period, step + forward_delay) + latency) /
  period)`` (its actions come from the previous act's observation: 1 when the step fits).

DP's latency shift ``L`` (``--dp-latency-steps``) is given, or ``auto``: the whole control
periods of ``--expected-latency-ms``, ``L = floor(latency / period)``, per model (each has its
own control rate), capped where the chunk still holds the queue (and, for async / rtc, a
switch at least one step ahead).  It suits clients that keep several acts in flight
(``rnrdp-client --acts-in-flight``), whose actions all land ``L`` periods after their
observations; the automatic ``d`` then counts only the latency beyond ``L`` periods.

``/models`` reports each model's ``execution``, ``delay_steps`` with how it was chosen
(``delay_source``), RTC's ``overlap`` and ``rtc_beta``, and DP's ``latency_steps`` with
``latency_source``.
"""

from __future__ import annotations

import logging
import math
import statistics
import time
from dataclasses import dataclass

log = logging.getLogger("rnrdp_server")


@dataclass(frozen=True)
class ExecutionSettings:
    """The execution flags of ``rnrdp-serve`` (:class:`rnrdp_server.config.ModelsConfig`)."""

    rnrdp_modes: tuple[str, ...] = ("relay",)
    delay_steps: int | None = None  # None: auto
    expected_latency_ms: float = 0.0
    rtc_overlap: int | None = None
    rtc_beta: float = 5.0
    forward_delay_ms: float = 0.0  # the engine's --forward-delay-ms (counted into auto d)
    dp_latency_steps: int | None = 0  # DP: L, the plan executed L steps after the observation's; None: auto
    expected_sessions: int = 1  # the batch a chunk is timed at for the automatic d
    delay_slack_steps: int = 1  # control periods the automatic d adds beyond the measured ones


def add_arguments(parser) -> None:
    """``rnrdp-serve``'s execution flags (one argument group)."""
    x = parser.add_argument_group("execution under delay (docs: realtime)")
    x.add_argument(
        "--rnrdp-modes", default="relay", metavar="MODE[,MODE]",
        help="RNR-DP checkpoints given without a mode: relay (a relay step before each reply), pipelined (the head "
             "at once, the next step after the reply: <task>-rnrdp-pipelined), lookahead (the buffer's plan for "
             "the step the action arrives at, d steps ahead: <task>-rnrdp-lookahead) and/or pipelined-lookahead "
             "(both: <task>-rnrdp-pipelined-lookahead) (default relay)",
    )
    x.add_argument(
        "--delay-steps", "--dp-delay-steps", dest="dp_delay_steps", default="auto", metavar="N|auto",
        help="DP -async / -rtc samplers (ddim8-rtc): control steps d between a chunk's start and its switch; RNR-DP "
             "lookahead and pipelined-lookahead: the slot executed (default auto: from the measured chunk or relay-step time, "
             "--forward-delay-ms and --expected-latency-ms over the control period)",
    )
    x.add_argument(
        "--expected-latency-ms", type=float, default=0.0, metavar="MS",
        help="DP -async / -rtc, RNR-DP (pipelined-)lookahead: the client's round-trip latency, counted into the automatic d "
             "(default 0)",
    )
    x.add_argument(
        "--rtc-overlap", type=int, default=None, metavar="N",
        help="RTC: actions from the current step guided towards the previous chunk (default T_p - T_o + 1 - T_a)",
    )
    x.add_argument("--rtc-beta", type=float, default=5.0, metavar="B", help="RTC: guidance-weight clip (default 5)")
    x.add_argument(
        "--dp-latency-steps", default="0", metavar="L|auto",
        help="DP (sync, -async, -rtc): each act executes its chunk's plan for L steps after its observation's, the "
             "step the action reaches a robot L control periods of round trip away (every chunk cut L slots later; "
             "the automatic d then counts only the latency beyond L periods); auto: the whole periods of "
             "--expected-latency-ms, for clients with several acts in flight (default 0)",
    )
    x.add_argument(
        "--delay-slack-steps", type=int, default=1, metavar="S",
        help="DP -async / -rtc: control periods of slack the automatic d adds to those the chunk and the latency span "
             "(default 1)",
    )
    x.add_argument(
        "--expected-sessions", type=int, default=1, metavar="N",
        help="DP -async / -rtc: the automatic d times a chunk at this batch, the sessions whose chunks start together "
             "(at most --max-batch) (default 1)",
    )


def parse_delay_steps(value: str) -> int | None:
    """``--delay-steps``: ``auto`` -> ``None``, else an int >= 1 (SpecError otherwise)."""
    from rnrdp_server.config import SpecError

    v = value.strip().lower()
    if v == "auto":
        return None
    if not v.isdigit() or int(v) < 1:
        raise SpecError(f"--delay-steps expects auto or an int >= 1, got {value!r}")
    return int(v)


def parse_latency_steps(value) -> int | None:
    """``--dp-latency-steps``: ``auto`` -> ``None``, else an int >= 0 (SpecError otherwise)."""
    from rnrdp_server.config import SpecError

    if isinstance(value, int) and not isinstance(value, bool):
        return value
    v = str(value).strip().lower()
    if v == "auto":
        return None
    if not v.isdigit():
        raise SpecError(f"--dp-latency-steps expects auto or an int >= 0, got {value!r}")
    return int(v)


def models_fields(args) -> dict:
    """The :class:`~rnrdp_server.config.ModelsConfig` fields of parsed execution flags."""
    return dict(rnrdp_modes=args.rnrdp_modes, delay_steps=parse_delay_steps(args.dp_delay_steps),
                expected_latency_ms=args.expected_latency_ms, rtc_overlap=args.rtc_overlap, rtc_beta=args.rtc_beta,
                dp_latency_steps=parse_latency_steps(args.dp_latency_steps), expected_sessions=args.expected_sessions,
                delay_slack_steps=args.delay_slack_steps)


def argv_of(m) -> list[str]:
    """The execution flags of a :class:`~rnrdp_server.config.ModelsConfig` ``m``."""
    out = ["--rnrdp-modes", ",".join(m.rnrdp_modes), "--delay-steps", str(m.delay_steps or "auto"),
           "--expected-latency-ms", repr(m.expected_latency_ms), "--rtc-beta", repr(m.rtc_beta),
           "--dp-latency-steps", "auto" if m.dp_latency_steps is None else str(m.dp_latency_steps),
           "--expected-sessions", str(m.expected_sessions), "--delay-slack-steps", str(m.delay_slack_steps)]
    return out + (["--rtc-overlap", str(m.rtc_overlap)] if m.rtc_overlap is not None else [])


def auto_delay(chunk_ms: float, nfe: int, forward_delay_ms: float, latency_ms: float, control_hz: float,
               dmax: int, slack: int = 0, batch: int = 1) -> tuple[int, str]:
    """``(d, why)``: the control steps a chunk's computation (timed at ``batch``) and the
    client's latency span, plus ``slack`` steps."""
    chunk = "chunk" if batch == 1 else f"chunk at batch {batch}"
    return _periods(chunk_ms + nfe * forward_delay_ms + latency_ms, control_hz, dmax, whole=False,
                    parts=f"{chunk} {chunk_ms:.1f} ms + {nfe} x {forward_delay_ms:g} ms knob + {latency_ms:g} ms latency",
                    cap=f"{dmax} (switches wait for the rest)", slack=slack)


def _periods(total_ms: float, control_hz: float, dmax: int, whole: bool, parts: str, cap: str,
             slack: int = 0) -> tuple[int, str]:
    """``(d, why)``: ``total_ms`` in control periods, capped at ``dmax``: the whole periods it
    spans (``whole``; 0 when inside one) or the periods it touches (at least 1); plus ``slack``."""
    period_ms = 1000.0 / control_hz
    if whole:
        want = int(math.floor(total_ms / period_ms + 1e-9))
    else:
        want = max(1, math.ceil(total_ms / period_ms - 1e-9))
    why = f"auto: {parts} = {total_ms:.1f} ms over a {period_ms:.1f} ms period"
    if slack:
        want += slack
        why += f", + {slack} step{'s' if slack > 1 else ''} of slack"
    if want > dmax:
        why += f" wants {want}, capped at {cap}"
    return min(want, dmax), why


def chunk_ms(policy, reps: int = 4, batch: int = 1) -> float:
    """Median wall time of one whole background chunk of ``batch`` sessions that start
    their chunks together (every NFE, RTC's guidance included; no knob)."""
    import torch

    times = []
    with torch.inference_mode():
        st = policy.new_state(list(range(batch)))
        obs = policy.zero_obs(batch)
        for _ in range(reps + 1):
            while True:  # acts until one starts the next chunk in the background (or must wait for it)
                policy.observe(st, obs)
                if bool(policy.wants_background(st).any()) or bool(policy.needs_forward(st).any()):
                    break
                policy.pop_action(st)
            t0 = time.perf_counter()
            while bool(policy.wants_background(st).any()) or bool(policy.needs_forward(st).any()):
                policy.forward(st)
            times.append((time.perf_counter() - t0) * 1e3)
            policy.pop_action(st)
    return statistics.median(times[1:])  # the first chunk warms up (and has no plan to guide towards)


def latency_steps(latency_ms: float, control_hz: float, most: int) -> tuple[int, str]:
    """``(L, why)`` for ``--dp-latency-steps auto``: the whole control periods of the
    client's round trip (one inside a period is on time), at most ``most``."""
    return _periods(latency_ms, control_hz, most, whole=True, parts=f"{latency_ms:g} ms latency",
                    cap=f"{most} (the most the chunk holds)")


def lookahead_delay(step_ms: float, forward_delay_ms: float, latency_ms: float, control_hz: float,
                    dmax: int) -> tuple[int, str]:
    """``(d, why)`` for RNR-DP ``lookahead``: the whole control periods between an
    observation and its action's arrival (a reply within the period is on time: ``d = 0``)."""
    return _periods(step_ms + forward_delay_ms + latency_ms, control_hz, dmax, whole=True,
                    parts=f"relay step {step_ms:.1f} ms + {forward_delay_ms:g} ms knob + {latency_ms:g} ms latency",
                    cap=f"the buffer's last slot {dmax}")


def pipelined_lookahead_delay(step_ms: float, forward_delay_ms: float, latency_ms: float, control_hz: float,
                              dmax: int) -> tuple[int, str]:
    """``(d, why)`` for RNR-DP ``pipelined-lookahead``: an action is computed from the previous
    act's observation, one period before its own, and its act waits only for the part of
    the owed step that overruns that period; so ``d = floor((max(period, step + knob) +
    latency) / period)``, 1 when the step fits and nothing else delays the reply."""
    period_ms = 1000.0 / control_hz
    return _periods(max(period_ms, step_ms + forward_delay_ms) + latency_ms, control_hz, dmax, whole=True,
                    parts=(f"max(period, relay step {step_ms:.1f} ms + {forward_delay_ms:g} ms knob) + "
                           f"{latency_ms:g} ms latency"), cap=f"the buffer's last slot {dmax}")


def relay_step_ms(policy, reps: int = 8) -> float:
    """Median wall time of one relay step (act) of a laddered ``B = 1`` session."""
    import torch

    times = []
    with torch.inference_mode():
        st = policy.new_state(0)
        obs = policy.zero_obs(1)
        policy.act(st, obs)  # laddering
        for _ in range(reps):
            t0 = time.perf_counter()
            policy.act(st, obs)
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def resolve_delays(models, settings: ExecutionSettings) -> None:
    """Set ``d`` on every served DP ``async`` / ``rtc`` and RNR-DP ``lookahead`` model (module
    docstring); ValueError (one line) for a given ``d`` or overlap that does not fit a chunk
    (or the buffer)."""
    from rnrdp.dp import DiffusionPolicy
    from rnrdp.dp_async import AsyncDiffusionPolicy, max_delay
    from rnrdp.relay_lookahead import LookaheadRelayPolicy

    for m in models:
        pol = m.policy
        if isinstance(pol, LookaheadRelayPolicy):
            _resolve_lookahead(m, settings)
            continue
        L = 0
        if isinstance(pol, DiffusionPolicy) and pol.cfg.kind == "dp":
            L = _resolve_latency(m, settings)
        if not isinstance(pol, AsyncDiffusionPolicy):
            continue
        pol.prepare()
        c = pol.cfg
        hz = float(c.control_hz or 20.0)
        dmax = max_delay(c.pred_horizon, c.obs_horizon, c.action_horizon, L)
        if settings.delay_steps is not None:
            d, why = settings.delay_steps, "given (--delay-steps)"
        else:  # the latency the L-step shift covers is not counted twice
            n = max(1, settings.expected_sessions)
            d, why = auto_delay(chunk_ms(pol, batch=n), pol.num_inference_steps, settings.forward_delay_ms,
                                max(0.0, settings.expected_latency_ms - L * 1000.0 / hz), hz, dmax,
                                slack=settings.delay_slack_steps, batch=n)
        try:
            pol.set_delay(d, settings.rtc_overlap)
        except ValueError as e:
            raise ValueError(f"model {m.name}: {e}") from None
        m.delay_source = why
        log.info("model %s: %s execution, d = %d control steps (%s)%s", m.name, pol.execution, d, why,
                 f", RTC overlap {pol.overlap}, beta {pol.beta:g}" if pol.execution == "rtc" else "")


def _resolve_latency(m, settings: ExecutionSettings) -> int:
    """Set and return a DP model's ``L`` (given, or ``auto`` from the expected latency)."""
    from rnrdp.dp_async import AsyncDiffusionPolicy

    pol = m.policy
    c = pol.cfg
    L = settings.dp_latency_steps
    if L is None:
        # async / rtc keep room for a switch at least one step ahead of the shifted queue
        most = c.pred_horizon - (c.obs_horizon - 1) - c.action_horizon - isinstance(pol, AsyncDiffusionPolicy)
        L, m.latency_source = latency_steps(settings.expected_latency_ms, float(c.control_hz or 20.0), max(0, most))
    else:
        m.latency_source = "given (--dp-latency-steps)"
    if L:
        try:
            pol.set_latency(L)
        except ValueError as e:
            raise ValueError(f"model {m.name}: --dp-latency-steps {L}: {e}") from None
    return L


def _resolve_lookahead(m, settings: ExecutionSettings) -> None:
    pol = m.policy
    c = pol.cfg
    if settings.delay_steps is not None:
        d, why = settings.delay_steps, "given (--delay-steps)"
    else:
        rule = pipelined_lookahead_delay if pol.background else lookahead_delay
        d, why = rule(relay_step_ms(pol), settings.forward_delay_ms, settings.expected_latency_ms,
                      float(c.control_hz or 20.0), c.buffer_size - 1)
    try:
        pol.set_lookahead(d)
    except ValueError as e:
        raise ValueError(f"model {m.name}: {e}") from None
    m.delay_source = why
    log.info("model %s: %s execution, d = %d control steps (%s)", m.name, pol.execution, d, why)
