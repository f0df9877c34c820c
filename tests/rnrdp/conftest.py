import pytest
import torch

from rnrdp.config import PolicyConfig
from rnrdp.dp import DiffusionPolicy
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model
from rnrdp.relay import RelayPolicy

SMALL = dict(down_dims=(16, 32, 64), step_embed_dim=16)


def make_policy(kind="rnrdp", obs_dim=5, action_dim=3, seed=0, **kw):
    torch.manual_seed(seed)
    cfg = PolicyConfig(kind=kind, obs_dim=obs_dim, action_dim=action_dim, **{**SMALL, **kw.pop("cfg", {})})
    on = MinMaxNormalizer(low=-torch.ones(obs_dim) * 2, high=torch.ones(obs_dim) * 2)
    an = MinMaxNormalizer(low=-torch.ones(action_dim) * 3, high=torch.ones(action_dim) * 3)
    cls = RelayPolicy if kind == "rnrdp" else DiffusionPolicy
    return cls(cfg, build_model(cfg), on, an, **kw)


@pytest.fixture
def relay_policy():
    return make_policy("rnrdp", cfg=dict(buffer_size=8))


@pytest.fixture
def policy_factory():
    return make_policy
