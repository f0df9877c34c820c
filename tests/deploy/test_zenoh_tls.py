"""deploy/zenoh-tls/: a router with mTLS and access control keeps rogue processes out.

A throwaway CA and certificates are made with openssl; the deploy files are used as they
ship, with only their certificate paths pointed at them.  Then: a process without a
certificate (or with one from another CA) cannot join; a real rnrdp-serve and a robot's
PolicyClient work; a rogue holding a stolen *robot* certificate declares the model's
queryables and answers offers and acts, and is never asked.  The same rogue on an
unprotected router wins the session: what the docs say a client cannot detect.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rnrdp_client import PolicyClient, wire
from rnrdp_server.testing import ServerProcess, ZenohRouter, make_checkpoint, make_test_pki

TLS = Path(__file__).resolve().parents[2] / "deploy" / "zenoh-tls"
MODEL = "tls-rnrdp"

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make the test certificates")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    made = make_test_pki(d / "tls", {"router": "rnrdp-router", "server": "rnrdp-server", "robot": "rnrdp-robot",
                                     "rogue": "rnrdp-robot"})
    foreign = make_test_pki(d / "foreign", {"robot": "rnrdp-robot"}, ca_name="someone-else")
    confs = {}
    for name in ("router", "server", "robot"):  # the shipped files, certificates from the test CA
        text = (TLS / f"{name}.json5").read_text().replace("/etc/rnrdp/tls/", str(d / "tls") + "/")
        confs[name] = d / f"{name}.json5"
        confs[name].write_text(text)
    return {"dir": d, "files": made, "foreign": foreign, "confs": confs}


def _client_conf(endpoint: str, ca: str | None, cert: tuple[str, str] | None):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"client"')
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    tls = {"enable_mtls": True}
    if ca:
        tls["root_ca_certificate"] = ca
    if cert:
        tls.update(connect_certificate=cert[0], connect_private_key=cert[1])
    c.insert_json5("transport/link/tls", json.dumps(tls))
    return c


class Rogue:
    """A process that declares the model's whole key tree and answers everything with fake
    data: offers that look idle, creates, and acts with an all-zero action."""

    def __init__(self, conf):
        import zenoh

        self.calls: list[str] = []
        self.session = zenoh.open(conf)
        self.q = self.session.declare_queryable(f"rnrdp/{MODEL}/**", self._answer)

    def _answer(self, query) -> None:
        key = str(query.key_expr)
        self.calls.append(key)
        if key.endswith("/offer"):
            body = {"replica_id": "rogue", "sessions": -1, "busy_sessions": 0, "max_sessions": 10**6}
        elif key.endswith("/create"):
            body = {"session_id": "rogue." + "0" * 32, "replica_id": "rogue", "nfe": 0}
        else:
            body = {"action": np.zeros(3, np.float32), "step": 0, "nfe": 1, "replica_id": "rogue"}
        query.reply(query.key_expr, wire.encode(body))

    def close(self) -> None:
        self.q.undeclare()
        self.session.close()


def _server(ckpt: str, endpoint: str, conf: str | None) -> ServerProcess:
    args = ["--ckpt", f"{MODEL}={ckpt}", "--no-http", "--zenoh", "--zenoh-mode", "client", "--zenoh-connect", endpoint,
            "--replica-id", "real", "--torch-threads", "1"]
    return ServerProcess(args + (["--zenoh-config", conf] if conf else [])).start()


def test_mtls_and_access_control_keep_rogues_out(pki, tmp_path):
    import zenoh

    ckpt = make_checkpoint(tmp_path / "t.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=4)
    files, confs = pki["files"], pki["confs"]
    with ZenohRouter(config_file=str(confs["router"]), scheme="tls") as router:
        ep = router.endpoint
        # no certificate, or one from another CA: the router refuses the session itself
        for cert in (None, pki["foreign"]["robot"]):
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                zenoh.open(_client_conf(ep, files["ca"][0], cert))
        srv = _server(ckpt, ep, str(confs["server"]))
        rogue = Rogue(_client_conf(ep, files["ca"][0], files["rogue"]))  # a stolen robot certificate
        try:
            with PolicyClient(f"zenoh:{ep}", zenoh_mode="client", zenoh_config=str(confs["robot"]), seed=1) as pc:
                pc.create(first_obs=np.zeros(5, np.float32))
                acts = [pc.act(np.full(5, 0.1 * t, np.float32)) for t in range(5)]
                assert pc.replica_id == "real" and pc.last_timing["replica_id"] == "real"
                assert pc.info()["replica_id"] == "real"
            assert not any(np.allclose(a, 0) for a in acts)  # the real policy's actions, not the rogue's zeros
            # rnrdp-client takes the same settings
            cli = subprocess.run([str(Path(sys.executable).parent / "rnrdp-client"), "--list-models", "--json",
                                  "--server", f"zenoh:{ep}", "--zenoh-mode", "client", "--zenoh-config", str(confs["robot"])],
                                 capture_output=True, text=True, timeout=120)
            assert cli.returncode == 0, cli.stderr
            assert [(m["name"], m["replicas"]) for m in json.loads(cli.stdout)] == [(MODEL, ["real"])]
            assert rogue.calls == []  # access control: a robot certificate may ask, never answer
            asked = [r.ok for r in rogue.session.get("rnrdp/models", timeout=5)]
            assert asked and wire.decode(asked[0].payload.to_bytes())["replica_id"] == "real"  # it is on the network
        finally:
            rogue.close()
            assert srv.stop() == 0, srv.log_tail()


def test_without_them_a_rogue_peer_takes_the_session(tmp_path):
    """The threat the TLS config removes: on an open router a rogue that answers offers as
    the least loaded replica gets the session, and its fake actions look like any others."""
    ckpt = make_checkpoint(tmp_path / "t.pt", "rnrdp", obs_dim=5, action_dim=3, buffer_size=4)
    with ZenohRouter() as router:
        srv = _server(ckpt, router.endpoint, None)
        from rnrdp_server.zenoh_transport import make_config

        rogue = Rogue(make_config(mode="client", connect=[router.endpoint], multicast_scouting=False))
        try:
            with PolicyClient(f"zenoh:{router.endpoint}", zenoh_mode="client", seed=1) as pc:
                pc.create(first_obs=np.zeros(5, np.float32))
                a = pc.act(np.zeros(5, np.float32))
                assert pc.replica_id == "rogue" and np.allclose(a, 0)
            assert any(k.endswith("/act") for k in rogue.calls)
        finally:
            rogue.close()
            assert srv.stop() == 0, srv.log_tail()
