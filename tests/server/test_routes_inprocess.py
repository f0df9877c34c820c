"""The ASGI fast path and the FastAPI route of ``POST /session/{id}/act`` behave identically
(in process, through Starlette's test client)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from starlette.testclient import TestClient

from rnrdp_client import wire
from rnrdp_server.config import ServeConfig
from rnrdp_server.engine import Engine, ServedModel
from rnrdp_server.http_app import build_app


@pytest.fixture(scope="module")
def apps(policies):
    out = {}
    engines = []
    for fast in (True, False):
        eng = Engine([ServedModel("r", policies["tiny-rnrdp"])], ServeConfig(fast_path=fast, max_body_bytes=2048, max_wait_ms=0,
                                                                         replica_id="inproc"))
        eng.start(warmup=False)
        engines.append(eng)
        out[fast] = TestClient(build_app(eng))
    yield out
    for e in engines:
        e.stop()


def _strip(body):
    if isinstance(body, dict):
        return {k: _strip(v) for k, v in body.items() if k not in ("timing", "idle_s", "created_at")}
    if isinstance(body, np.ndarray):
        return body.tolist()
    return body


CASES = [
    ("good", wire.encode({"obs": np.ones(5, np.float32), "seed": 3}), {"content-type": "application/msgpack"}),
    ("again", wire.encode({"obs": np.zeros(5, np.float32)}), {"content-type": "application/msgpack"}),
    ("json", json.dumps({"obs": [0.5] * 5}).encode(), {"content-type": "application/json"}),
    ("json reply", wire.encode({"obs": np.zeros(5, np.float32)}), {"content-type": "application/msgpack", "accept": "application/json"}),
    ("no content type", wire.encode({"obs": np.zeros(5, np.float32)}), {}),
    ("bad shape", wire.encode({"obs": np.zeros(3, np.float32)}), {"content-type": "application/msgpack"}),
    ("nan", wire.encode({"obs": [float("nan")] * 5}), {"content-type": "application/msgpack"}),
    ("garbage", b"\xc1\xc1", {"content-type": "application/msgpack"}),
    ("form", b"a=1", {"content-type": "application/x-www-form-urlencoded"}),
    ("too big", wire.encode({"obs": np.zeros(5000, np.uint8)}), {"content-type": "application/msgpack"}),
    ("unknown field", wire.encode({"obs": [0.0] * 5, "x": 1}), {"content-type": "application/msgpack"}),
]


def _decode(r):
    ctype = r.headers.get("content-type", "")
    return ctype.split(";")[0], (r.json() if "json" in ctype else wire.decode(r.content))


def test_fast_path_equals_fastapi_route(apps):
    for name, body, headers in CASES:
        got = {}
        for fast, client in apps.items():
            r = client.post("/session/s1/act", content=body, headers=headers)
            ctype, b = _decode(r)
            got[fast] = (r.status_code, ctype, _strip(b))
        assert got[True] == got[False], name
    for sid in ("bad id", "x" * 200):
        got = {}
        for fast, client in apps.items():
            r = client.post(f"/session/{sid}/act", content=CASES[0][1], headers=CASES[0][2])
            got[fast] = (r.status_code, _decode(r)[1]["error"]["code"])
        assert got[True] == got[False] == (422, "invalid_id"), sid


def test_other_routes_in_process(apps):
    c = apps[True]
    r = c.get("/models")
    assert r.status_code == 200 and r.json()["models"][0]["name"] == "r"
    r = c.post("/session", content=json.dumps({"session_id": "p1", "obs": [0.0] * 5}), headers={"content-type": "application/json"})
    assert r.status_code == 201 and r.json()["nfe"] == 7
    r = c.post("/session/p1/act", content=json.dumps({"obs": [0.0] * 5, "create": False}), headers={"content-type": "application/json"})
    assert r.status_code == 200 and r.json()["nfe"] == 1
    r = c.post("/session", content=b"", headers={"content-type": "application/msgpack"})
    sid = _decode(r)[1]["session_id"]  # a server-named id is pinned to its replica: <replica>.<32 hex>
    assert r.status_code == 201 and sid.startswith("inproc.") and len(sid) == len("inproc.") + 32
    assert r.headers["x-rnrdp-replica"] == "inproc" and _decode(r)[1]["replica_id"] == "inproc"
    assert c.get("/openapi.json").status_code == 200
