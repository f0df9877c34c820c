"""``rnrdp-serve --ckpt DIR``: a checkpoint folder served by a real server (issue 29)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rnrdp.checkpoint import load_checkpoint, load_policy, save_checkpoint
from rnrdp_server.config import parse_ckpt_spec
from rnrdp_server.testing import ServerProcess, make_checkpoint
from rnrdp_sim.inprocess import parse_ckpt_arg

pytestmark = pytest.mark.integration  # a real rnrdp-serve process

OBS_DIM = 5


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """The same tiny RNR-DP and DP checkpoints as .pt files and as folders."""
    d = tmp_path_factory.mktemp("folders")
    out = {}
    for kind, task in (("rnrdp", "tiny"), ("dp", "tinydp")):
        pt = make_checkpoint(d / f"{task}.pt", kind, obs_dim=OBS_DIM, seed=2, task=task)
        save_checkpoint(d / task, load_checkpoint(pt))
        out[kind] = (pt, d / task)
    return out


@pytest.fixture(scope="module")
def folder_server(folders):
    srv = ServerProcess([
        "--ckpt", str(folders["rnrdp"][1]),
        "--ckpt", f"{folders['dp'][1]}/:ddim8",  # a folder written with its slash, then a sampler
        "--http", "127.0.0.1:0", "--precision", "fp32", "--torch-threads", "1",
    ]).start()
    yield srv
    rc = srv.stop()
    assert rc == 0, srv.log_tail()


@pytest.mark.parametrize("kind, model, kw", [
    ("rnrdp", "tiny-rnrdp", {}),
    ("dp", "tinydp-dp-ddim8", {"sampler": "ddim", "num_inference_steps": 8}),
])
def test_a_served_folder_acts_like_its_file(folder_server, folders, kind, model, kw):
    from rnrdp_client import PolicyClient, list_models

    served = {m["name"]: m for m in list_models(folder_server.http)}
    assert served[model]["checkpoint"].rstrip("/") == str(folders[kind][1])
    obs = np.random.default_rng(4).normal(size=OBS_DIM).astype(np.float32)
    pc = PolicyClient(folder_server.http, model=model, seed=9)
    try:
        got = pc.act(obs)
    finally:
        pc.close()
    ref = load_policy(folders[kind][0], compile=False, **kw)  # the .pt the folder came from, in process
    with torch.no_grad():
        want = ref.act(ref.new_state(9), torch.as_tensor(obs)[None])[0][0].numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_folder_specs_parse_like_file_specs():
    assert parse_ckpt_spec("runs/relocate/").path == "runs/relocate/"
    s = parse_ckpt_spec("fast=runs/relocate-dp/:ddim8")
    assert (s.name, s.path, s.sampler.suffix) == ("fast", "runs/relocate-dp/", "ddim8")
    assert parse_ckpt_spec("runs/relocate:pipelined").rnrdp_mode == "pipelined"
    assert parse_ckpt_arg("runs/relocate-dp:ddim8") == ("runs/relocate-dp", "ddim8")
    assert parse_ckpt_arg("runs/relocate-dp/") == ("runs/relocate-dp/", None)
