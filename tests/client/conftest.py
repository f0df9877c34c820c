"""Fixtures: a tiny checkpoint and a real ``rnrdp-serve`` (HTTP + Zenoh) for client tests."""

from __future__ import annotations

import numpy as np
import pytest

from rnrdp_server.testing import ServerProcess, free_port, make_checkpoint

OBS_DIM, ACT_DIM = 4, 2


@pytest.fixture(scope="session")
def ckpt(tmp_path_factory):
    d = tmp_path_factory.mktemp("client-ckpts")
    return make_checkpoint(d / "c.pt", "rnrdp", obs_dim=OBS_DIM, action_dim=ACT_DIM, buffer_size=6, seed=3, task="Cli")


@pytest.fixture(scope="session")
def reference(ckpt):
    """``reference(seed, obs_seq) -> (N, C_a)`` from the in-process policy."""
    import torch

    from rnrdp.checkpoint import load_policy

    torch.set_num_threads(1)
    pol = load_policy(ckpt)

    def run(seed, obs_seq):
        st = pol.new_state(seed)
        with torch.no_grad():
            return np.stack([pol.act(st, torch.as_tensor(np.asarray(o, np.float32))[None])[0][0].numpy() for o in obs_seq])

    return run


def serve_args(ckpt: str, http_port: int = 0, zenoh_port: int | None = None, extra=()):
    # fp32: replies are compared with in-process fp32 policies
    args = ["--ckpt", ckpt, "--http", f"127.0.0.1:{http_port}", "--torch-threads", "1", "--precision", "fp32", *extra]
    if zenoh_port is not None:
        args += ["--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}"]
    return args


@pytest.fixture(scope="session")
def make_server():
    """``make_server(args) -> started ServerProcess`` (stopped at the end of the session)."""
    started = []

    def make(args):
        s = ServerProcess(list(args)).start()
        started.append(s)
        return s

    yield make
    for s in started:
        s.stop()


@pytest.fixture(scope="session")
def server_args():
    return serve_args


@pytest.fixture(scope="session")
def server(ckpt, make_server):
    zport = free_port()
    srv = make_server(serve_args(ckpt, 0, zport))
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    return srv


@pytest.fixture(scope="session")
def obs_seq():
    def make(n, seed=0):
        rng = np.random.default_rng(seed)
        return [rng.uniform(-2, 2, OBS_DIM).astype(np.float32) for _ in range(n)]

    return make
