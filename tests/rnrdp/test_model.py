import pytest
import torch

from rnrdp.config import PolicyConfig, get_task
from rnrdp.model import NoiseAwareUnet1D, count_parameters
from rnrdp.policy import build_model


@pytest.mark.parametrize("full_res_skip", [False, True])
@pytest.mark.parametrize("f", [1, 3, 4, 5, 16, 32, 48, 56, 64, 72, 74, 84])
def test_accepts_any_horizon(f, full_res_skip):
    m = NoiseAwareUnet1D(
        action_dim=7, obs_cond_dim=2 * 11, down_dims=(16, 32, 64), step_embed_dim=16, full_res_skip=full_res_skip
    )
    x = torch.randn(2, f, 7)
    y = m(x, torch.randint(0, f, (2, f)), torch.randn(2, 22))
    assert y.shape == (2, f, 7)


@pytest.mark.parametrize(
    "task,paper_params", [("Relocate", 4.66e6), ("Door", 4.66e6), ("Hammer", 4.77e6), ("StackCube-v0", 4.91e6)]
)
def test_parameter_count_matches_paper_table_11(task, paper_params):
    t = get_task(task)
    cfg = PolicyConfig.for_task(task, "rnrdp")
    n = count_parameters(build_model(cfg))
    assert abs(n - paper_params) / paper_params < 0.10, (task, n)
    assert cfg.buffer_size == t.buffer_size


def test_conditioning_is_per_slot_and_changes_the_output():
    """Noise-aware conditioning: each slot sees its own level; changing one slot's level or
    the observation changes the prediction."""
    torch.manual_seed(0)
    m = NoiseAwareUnet1D(action_dim=3, obs_cond_dim=8, down_dims=(16, 32, 64), step_embed_dim=16).eval()
    x, obs = torch.randn(1, 12, 3), torch.randn(1, 8)
    lv = torch.arange(12)[None]
    cond = m.conditioning(lv, obs)
    assert cond.shape == (1, 12, 16 + 8)
    assert not torch.allclose(cond[0, 0, :16], cond[0, 1, :16])  # distinct level embeddings
    assert torch.equal(cond[0, 0, 16:], cond[0, 5, 16:])  # same obs on every slot
    base = m(x, lv, obs)
    lv2 = lv.clone()
    lv2[0, 7] = 0
    assert not torch.allclose(base, m(x, lv2, obs))
    assert not torch.allclose(base, m(x, lv, obs + 1))


def test_gradients_flow_to_every_parameter():
    m = NoiseAwareUnet1D(action_dim=3, obs_cond_dim=4, down_dims=(16, 32, 64), step_embed_dim=16)
    m(torch.randn(4, 9, 3), torch.randint(0, 9, (4, 9)), torch.randn(4, 4)).pow(2).mean().backward()
    dead = [n for n, p in m.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, dead


def test_split_film_equals_film_on_the_concatenated_sequence():
    """The factorised FiLM is the paper's Linear(Mish([emb ; obs])) on every slot."""
    torch.manual_seed(1)
    m = NoiseAwareUnet1D(action_dim=3, obs_cond_dim=8, down_dims=(16, 32, 64), step_embed_dim=16)
    lv, obs = torch.randint(0, 12, (2, 12)), torch.randn(2, 8)
    cond = m.conditioning(lv, obs)  # (B, L, C_emb + T_o*C_o)
    block = m.down[0][0]
    explicit = block.cond_encoder(cond).transpose(1, 2)
    torch.testing.assert_close(block.film(m.level_encoder(lv), obs), explicit, atol=1e-5, rtol=1e-5)


def test_shared_levels_broadcast_over_the_batch():
    torch.manual_seed(2)
    m = NoiseAwareUnet1D(action_dim=3, obs_cond_dim=4, down_dims=(16, 32, 64), step_embed_dim=16).eval()
    x, obs = torch.randn(3, 10, 3), torch.randn(3, 4)
    lv = torch.arange(10)[None]
    torch.testing.assert_close(m(x, lv, obs), m(x, lv.expand(3, -1), obs), atol=1e-5, rtol=1e-5)
