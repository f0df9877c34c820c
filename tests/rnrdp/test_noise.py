"""The hashed device-side noise streams: the same integers as their plain-Python oracle,
independent of batch composition, standard normal, and (where CUDA exists) the same on the GPU."""

from __future__ import annotations

import pytest
import torch

from rnrdp import noise

SEEDS = [0, 1, 7, -3, 2**62 + 5, -(2**63)]
COUNTERS = [0, 1, 2, 99, 12345, 2**40]

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")


def test_hashed_bits_equal_the_plain_integer_reference():
    s, c = torch.tensor(SEEDS), torch.tensor(COUNTERS)
    bits = noise.hashed_bits(s, c, 37)
    assert bits.dtype == torch.long and bits.shape == (len(SEEDS), 37)
    for i, (seed, counter) in enumerate(zip(SEEDS, COUNTERS)):
        assert bits[i].tolist() == noise.hashed_bits_reference(seed, counter, 37)


def test_a_row_depends_only_on_its_own_seed_and_counter():
    shape = (8, 3)
    together = noise.draw_hashed(torch.tensor(SEEDS), torch.tensor(COUNTERS), shape)
    for i, (seed, counter) in enumerate(zip(SEEDS, COUNTERS)):
        alone = noise.draw_hashed(torch.tensor([seed]), torch.tensor([counter]), shape)
        assert torch.equal(alone[0], together[i])
    # another batch composition: reversed, with strangers in between
    mixed_s = [SEEDS[2], 555, SEEDS[0], 556]
    mixed_c = [COUNTERS[2], 3, COUNTERS[0], 4]
    mixed = noise.draw_hashed(torch.tensor(mixed_s), torch.tensor(mixed_c), shape)
    assert torch.equal(mixed[0], together[2]) and torch.equal(mixed[2], together[0])


def test_draws_differ_across_seeds_and_counters_and_look_standard_normal():
    a = noise.draw_hashed(torch.tensor([1, 1, 2]), torch.tensor([0, 1, 0]), (84, 30))
    assert not torch.allclose(a[0], a[1]) and not torch.allclose(a[0], a[2])
    big = noise.draw_hashed(torch.arange(400), torch.zeros(400, dtype=torch.long), (50, 50)).flatten()
    assert torch.isfinite(big).all()
    assert abs(float(big.mean())) < 0.01 and abs(float(big.std()) - 1) < 0.01
    # tails: P(|z| > 3) = 0.0027 for a standard normal
    assert 0.0015 < float((big.abs() > 3).float().mean()) < 0.004


def test_policy_noise_path_selection(policy_factory):
    p = policy_factory("rnrdp", cfg=dict(buffer_size=6))
    assert not p.noise_on_device  # CPU: the generator streams every pinned action came from
    st = p.new_state([3, 4])
    ref = noise.draw(st.seed, st.counter, (2, 3))
    assert torch.equal(p._noise(st, (2, 3)), ref) and st.counter.tolist() == [2, 2]
    p.hashed_noise = True  # the CPU reference of a CUDA policy
    st = p.new_state([3, 4])
    assert torch.equal(st.buffer, noise.draw_hashed(torch.tensor([3, 4]), torch.tensor([0, 0]), (6, 3)))
    rows = torch.tensor([True, False])
    out = p._noise(st, (2, 3), rows=rows)
    assert torch.equal(out[0], noise.draw_hashed(torch.tensor([3]), torch.tensor([1]), (2, 3))[0])
    assert torch.equal(out[1], torch.zeros(2, 3)) and st.counter.tolist() == [2, 1]


@cuda
def test_cuda_draws_equal_the_cpu_ones():
    s, c = torch.tensor(SEEDS), torch.tensor(COUNTERS)
    assert torch.equal(noise.hashed_bits(s.cuda(), c.cuda(), 500).cpu(), noise.hashed_bits(s, c, 500))
    gpu = noise.draw_hashed(s.cuda(), c.cuda(), (50, 10)).cpu()
    torch.testing.assert_close(gpu, noise.draw_hashed(s, c, (50, 10)), rtol=1e-5, atol=1e-5)
