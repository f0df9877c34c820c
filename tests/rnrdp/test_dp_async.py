"""DP executed asynchronously (rnrdp.dp_async): which chunk each act executes, from which
observation, and that batching changes nothing."""

import pytest
import torch

from rnrdp.dp import DiffusionPolicy
from rnrdp.dp_async import AsyncDiffusionPolicy, max_delay
from tests.rnrdp.conftest import make_policy

T_P, T_O, T_A = 16, 2, 8


def _pair(mode="async", d=3, **kw):
    sync = make_policy("dp", sampler="ddim", num_inference_steps=4, cfg=dict(pred_horizon=T_P, obs_horizon=T_O,
                                                                              action_horizon=T_A))
    asy = AsyncDiffusionPolicy(sync.cfg, sync.model, sync.obs_normalizer, sync.action_normalizer, sampler="ddim",
                               num_inference_steps=4, mode=mode, delay_steps=d, **kw)
    return sync, asy


def _obs(t):
    return torch.tensor([[0.1 * t, -0.05 * t, 0.3, 0.0, 0.02 * t]])


def _drive(pol, steps, seed=7, background=True):
    """Acts on a fixed observation stream; owed forwards run between acts (a server's
    background jobs).  Returns the actions (steps, C_a) and each act's observation window."""
    st = pol.new_state(seed)
    acts, windows = [], []
    with torch.inference_mode():
        for t in range(steps):
            a, _ = pol.act(st, _obs(t))
            acts.append(a[0])
            windows.append(st.obs.clone())
            while background and bool(pol.wants_background(st).any()):
                pol.forward(st)
    return torch.stack(acts), windows


def _chunk(sync, window, counter, seed=7):
    """The chunk a synchronous DP denoises from ``window`` with noise draw ``counter`` (raw
    action space)."""
    st = sync.new_state(seed)
    st.obs, st.has_obs, st.counter = window, torch.ones(1, dtype=torch.bool), torch.tensor([counter])
    with torch.inference_mode():
        while bool(sync.needs_forward(st).any()):
            sync.forward(st)
    return sync.action_normalizer.unnormalize(st.chunk)[0]


@pytest.mark.parametrize("d", [1, 3, 7])
def test_each_act_executes_the_chunk_of_d_acts_earlier_skipping_d(d):
    """Chunk k (k >= 1) starts at act k*T_a - d on that act's window, and acts k*T_a ..
    (k+1)*T_a - 1 execute its slots start + d .. start + d + T_a - 1."""
    sync, asy = _pair(d=d)
    acts, windows = _drive(asy, 4 * T_A)
    start = T_O - 1
    first = _chunk(sync, windows[0], 0)
    assert torch.allclose(acts[:T_A], first[start:start + T_A], atol=1e-6)
    for k in range(1, 4):
        chunk = _chunk(sync, windows[k * T_A - d], k)
        got = acts[k * T_A:(k + 1) * T_A]
        assert torch.allclose(got, chunk[start + d:start + d + T_A], atol=1e-6), (k, d)
        other = _chunk(sync, windows[k * T_A], k)  # the newest window would give other actions
        assert not torch.allclose(got, other[start + d:start + d + T_A], atol=1e-4)


@pytest.mark.parametrize("mode", ["async", "rtc"])
def test_a_latency_shift_cuts_every_chunk_l_slots_later(mode):
    """With latency_steps L the same chunks are denoised from the same windows, and each act
    executes the slot L later: the plan for the step its action reaches the robot."""
    L, d = 2, 3
    sync, asy = _pair(mode=mode, d=d)
    asy.set_latency(L)
    acts, windows = _drive(asy, 3 * T_A)
    start = T_O - 1 + L
    first = _chunk(sync, windows[0], 0)
    assert torch.allclose(acts[:T_A], first[start:start + T_A], atol=1e-6)
    if mode == "rtc":
        return  # its later chunks are guided: the unguided reference does not apply
    for k in range(1, 3):
        chunk = _chunk(sync, windows[k * T_A - d], k)
        assert torch.allclose(acts[k * T_A:(k + 1) * T_A], chunk[start + d:start + d + T_A], atol=1e-6), k


def test_a_latency_shift_on_synchronous_dp_and_its_bounds():
    sync, asy = _pair(d=3)
    shifted = DiffusionPolicy(sync.cfg, sync.model, sync.obs_normalizer, sync.action_normalizer, sampler="ddim",
                              num_inference_steps=4)
    shifted.set_latency(3)
    got, windows = _drive(shifted, T_A)
    assert torch.allclose(got, _chunk(sync, windows[0], 0)[T_O - 1 + 3:T_O - 1 + 3 + T_A], atol=1e-6)
    assert shifted.metadata()["latency_steps"] == 3 and sync.metadata()["latency_steps"] == 0
    with pytest.raises(ValueError, match=r"latency_steps=8 must be an int in \[0, 7\]"):
        shifted.set_latency(8)
    assert max_delay(T_P, T_O, T_A, 5) == 2
    with pytest.raises(ValueError, match=r"delay_steps=3 must be in \[1, 2\] .*latency_steps=5"):
        asy.set_latency(5)  # d = 3 would no longer fit
    assert asy.latency_steps == 0 and asy.delay_steps == 3  # refused: nothing changed


def test_a_late_chunk_is_waited_for_and_gives_the_same_actions():
    """Without background forwards every switch waits for the chunk's NFEs; the actions are
    the same (a pure function of seed and observations)."""
    _, asy = _pair(d=3)
    eager, _ = _drive(asy, 3 * T_A)
    late, _ = _drive(asy, 3 * T_A, background=False)
    assert torch.equal(eager, late)


def test_nfes_per_act_background_and_waiting():
    _, asy = _pair(d=3)
    st = asy.new_state(0)
    waits = []
    with torch.inference_mode():
        for t in range(3 * T_A):
            _, nfe = asy.act(st, _obs(t))
            waits.append(int(nfe))
            while bool(asy.wants_background(st).any()):
                asy.forward(st)
    assert waits == [4] + [0] * (3 * T_A - 1)  # only the first chunk is waited for


def test_batch_mates_change_nothing():
    """A session's actions alone equal its row among others in every phase."""
    _, asy = _pair(mode="rtc", d=2)
    alone = [_drive(asy, 2 * T_A + 3, seed=s)[0] for s in (1, 2, 3)]
    st = asy.new_state([1, 2, 3])
    rows = []
    with torch.inference_mode():
        for t in range(2 * T_A + 3):
            obs = torch.cat([_obs(t)] * 3)
            a, _ = asy.act(st, obs)
            rows.append(a)
            while bool(asy.wants_background(st).any()):
                parts = st.split()
                todo = [i for i, p in enumerate(parts) if bool(asy.wants_background(p))]
                sub = type(st).stack([parts[i] for i in todo])
                asy.forward(sub)
                for i, p in zip(todo, sub.split()):
                    parts[i] = p
                st = type(st).stack(parts)
    batched = torch.stack(rows)  # (T, 3, C_a)
    for i in range(3):
        assert torch.allclose(batched[:, i], alone[i], atol=1e-5)


def test_state_snapshots_round_trip_mid_chunk():
    _, asy = _pair(mode="rtc", d=3)
    st = asy.new_state(4)
    with torch.inference_mode():
        for t in range(T_A - 2):  # the next chunk has started in the background
            asy.act(st, _obs(t))
        asy.forward(st)
        copy = type(st).from_tensors(st.to_tensors())
        a, _ = asy.act(st, _obs(99))
        b, _ = asy.act(copy, _obs(99))
    assert bool(st.denoising[0]) and torch.equal(a, b)


def test_bad_settings_name_the_bounds():
    dmax = max_delay(T_P, T_O, T_A)
    assert dmax == 7
    with pytest.raises(ValueError, match=r"delay_steps=8 must be in \[1, 7\]"):
        _pair(d=8)
    with pytest.raises(ValueError, match=r"overlap=16 must be in \[delay_steps=3, 15\]"):
        _pair(mode="rtc", d=3, overlap=16)
    with pytest.raises(ValueError, match="mode must be"):
        _pair(mode="sync")
    with pytest.raises(ValueError, match="beta"):
        _pair(mode="rtc", beta=0.0)


def test_metadata_reports_the_execution():
    sync, asy = _pair(mode="rtc", d=3)
    m = asy.metadata()
    assert (m["execution"], m["delay_steps"], m["overlap"], m["rtc_beta"]) == ("rtc", 3, 7, 5.0)
    assert isinstance(sync, DiffusionPolicy) and sync.metadata()["execution"] == "sync"
