"""Fixtures: tiny checkpoints and real ``rnrdp-serve`` processes on free loopback ports."""

from __future__ import annotations

import http.client
import json
import threading
from urllib.parse import urlsplit

import numpy as np
import pytest
import torch

from rnrdp_client import PolicyClient, wire
from rnrdp_server.testing import ServerProcess, free_port, make_checkpoint

OBS_DIM, ACT_DIM, F = 5, 3, 8

# Tiny models gain nothing from intra-op threads, and on a shared 2-core machine two
# processes with two spinning OpenMP threads each are many times slower than one each.
torch.set_num_threads(1)
SERVER_THREADS = ["--torch-threads", "1"]


@pytest.fixture(scope="session")
def ckpts(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpts")
    return {
        "rnrdp": make_checkpoint(d / "tiny.pt", "rnrdp", obs_dim=OBS_DIM, action_dim=ACT_DIM, buffer_size=F, seed=0),
        "dp": make_checkpoint(d / "tinydp.pt", "dp", obs_dim=OBS_DIM, action_dim=ACT_DIM, seed=1, task="tinydp"),
    }


@pytest.fixture(scope="session")
def server(ckpts):
    """The main server: RNR-DP 'tiny-rnrdp', DP 'tinydp-dp-ddpm' + 'tinydp-dp-ddim8' from one file."""
    zport = free_port()
    srv = ServerProcess(
        [
            "--ckpt", ckpts["rnrdp"],
            "--ckpt", ckpts["dp"],
            "--dp-samplers", "ddpm,ddim8",
            "--http", "127.0.0.1:0",
            "--zenoh", "--zenoh-no-multicast", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
            "--max-sessions", "500",
            "--precision", "fp32",  # compared with in-process fp32 policies (bf16 / auto: test_precision.py)
            *SERVER_THREADS,
        ]
    ).start()
    srv.zenoh = f"zenoh:tcp/127.0.0.1:{zport}"
    yield srv
    rc = srv.stop()
    assert rc == 0, srv.log_tail()


@pytest.fixture(scope="session")
def policies(ckpts):
    """In-process reference policies, keyed like the served models."""
    from rnrdp.checkpoint import load_policy

    return {
        "tiny-rnrdp": load_policy(ckpts["rnrdp"]),
        "tinydp-dp-ddpm": load_policy(ckpts["dp"], sampler="ddpm"),
        "tinydp-dp-ddim8": load_policy(ckpts["dp"], sampler="ddim", num_inference_steps=8),
    }


@pytest.fixture(scope="session")
def reference(policies):
    """``reference(model, seed, obs_seq) -> (actions (N, C_a), nfes)`` with ``policy.act``."""

    def run(model: str, seed: int, obs_seq, first_obs=None):
        p = policies[model]
        st = p.new_state(seed)
        acts, nfes = [], []
        with torch.no_grad():
            for o in obs_seq:
                a, n = p.act(st, torch.as_tensor(np.asarray(o, np.float32))[None])
                acts.append(a[0].numpy())
                nfes.append(int(n[0]))
        return np.stack(acts), nfes

    return run


class Bystander:
    """A session of ``tiny-rnrdp`` that acts between bad requests: each :meth:`check` is one
    act whose action and step must be exactly the in-process policy's, so nothing in
    between touched it.  ``pc`` is its client (close it when done)."""

    def __init__(self, url: str, seed: int, obs, want):
        from rnrdp_client import PolicyClient

        self.pc = PolicyClient(url, model="tiny-rnrdp", seed=seed)
        self.obs, self.want, self.i = obs, want, 0

    def check(self) -> None:
        a = self.pc.act(self.obs[self.i])
        np.testing.assert_allclose(a, self.want[self.i], rtol=1e-5, atol=1e-5)
        assert self.pc.last_timing["step"] == self.i
        self.i += 1


@pytest.fixture(scope="session")
def bystander(obs_seq, reference):
    """``bystander(url, seed, n=80)``: a :class:`Bystander` on that server, checked once."""

    def make(url: str, seed: int, n: int = 80) -> Bystander:
        obs = obs_seq(n, seed=seed)
        b = Bystander(url, seed, obs, reference("tiny-rnrdp", seed, obs)[0])
        b.check()
        return b

    return make


class Raw:
    """Bare HTTP requests (any body, any headers) on one connection."""

    def __init__(self, base: str):
        u = urlsplit(base)
        self.host, self.port = u.hostname, u.port
        self.conn = http.client.HTTPConnection(self.host, self.port, timeout=30)

    def request(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None):
        h = {"Content-Type": wire.MSGPACK, "Accept": wire.MSGPACK}
        h.update(headers or {})
        h = {k: v for k, v in h.items() if v is not None}
        try:
            self.conn.request(method, path, body=body, headers=h)
            r = self.conn.getresponse()
            data = r.read()
        except (http.client.HTTPException, OSError):
            self.conn.close()
            self.conn = http.client.HTTPConnection(self.host, self.port, timeout=30)
            raise
        if r.will_close:
            self.conn.close()
            self.conn = http.client.HTTPConnection(self.host, self.port, timeout=30)
        ctype = r.getheader("content-type") or ""
        if "json" in ctype:
            out = json.loads(data) if data else None
        elif "msgpack" in ctype:
            out = wire.decode(data) if data else None
        else:
            out = data
        return r.status, out, ctype

    def msg(self, method: str, path: str, msg=None, **kw):
        return self.request(method, path, wire.encode(msg) if msg is not None else None, **kw)

    def json(self, method: str, path: str, obj=None):
        body = json.dumps(obj).encode() if obj is not None else None
        return self.request(method, path, body, {"Content-Type": "application/json", "Accept": None})

    def close(self):
        self.conn.close()


@pytest.fixture(scope="session")
def raw_for():
    """``raw_for(base_url)`` -> a :class:`Raw` client (close it when done)."""
    return Raw


@pytest.fixture
def raw(server):
    r = Raw(server.http)
    yield r
    r.close()


def run_concurrent_sessions(n: int, session, timeout_s: float = 120.0) -> dict:
    """``session(i, start)`` in ``n`` threads at once (each calls ``start()`` when its client is
    ready, so their acts overlap); returns ``{i: result}`` and raises the first error."""
    results: dict = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(n)

    def run(i: int):
        try:
            results[i] = session(i, lambda: barrier.wait(timeout_s / 2))
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout_s)
    assert not errors, errors
    return results


def in_process_actions(pol, seed: int, obs) -> np.ndarray:
    """One session of ``pol`` in process, seed ``seed``, on the observations ``obs``: ``(T, C_a)``."""
    st = pol.new_state(seed)
    with torch.inference_mode():
        return np.stack([pol.act(st, torch.from_numpy(o)[None])[0][0].numpy() for o in obs])


def action_span(pol) -> np.ndarray:
    """What [-1, 1] maps to in raw units, per action dimension ``(C_a,)``."""
    return (2.0 / pol.action_normalizer.scale).numpy()


def act_concurrently(url: str, model: str, seeds: list[int], obs_seq, acts: int) -> tuple[dict, list[int]]:
    """Session ``i`` (seed ``seeds[i]``) acting on ``obs_seq(acts, seed=i)``, all at once:
    ``({i: actions (acts, C_a)}, the batch size of every act)``."""
    batches: list[int] = []

    def session(i, start):
        with PolicyClient(url, model=model, seed=seeds[i]) as pc:
            start()
            out = []
            for o in obs_seq(acts, seed=i):
                out.append(pc.act(o))
                batches.append(pc.last_timing["batch"])
            return np.stack(out)

    return run_concurrent_sessions(len(seeds), session), batches


@pytest.fixture(scope="session")
def obs_seq():
    """``obs_seq(n, seed)``: a reproducible list of observations."""

    def make(n: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        return [rng.uniform(-2, 2, OBS_DIM).astype(np.float32) for _ in range(n)]

    return make


def error_code(body) -> str:
    assert isinstance(body, dict) and "error" in body, body
    e = body["error"]
    assert isinstance(e["message"], str) and e["message"], body
    return e["code"]


@pytest.fixture(scope="session")
def code_of():
    return error_code
