"""``ZenohOptions``: one frozen object for the Zenoh settings, accepted by PolicyClient,
list_models and connect beside the older ``zenoh_*`` keywords."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from rnrdp_client import PolicyClient, ServerUnavailable, ZenohOptions, list_models
from rnrdp_client.options import resolve_api_key, zenoh_options
from rnrdp_client.transport import connect

TOL = dict(rtol=1e-5, atol=1e-5)


def test_defaults_and_frozen():
    o = ZenohOptions()
    assert (o.mode, o.connect, o.prefix, o.config_file, o.multicast) == ("peer", (), "rnrdp", None, None)
    assert o.multicast_scouting is True  # nothing to connect to: scout for it
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.mode = "client"
    one = ZenohOptions(connect="tcp/127.0.0.1:7447")  # a bare endpoint is one endpoint, not its characters
    assert one.connect == ("tcp/127.0.0.1:7447",) and one.multicast_scouting is False
    assert ZenohOptions(connect=["a/1", "b/2"], multicast=True).connect == ("a/1", "b/2")
    assert ZenohOptions(connect=["a/1"], multicast=True).multicast_scouting is True
    assert hash(one) == hash(ZenohOptions(connect=("tcp/127.0.0.1:7447",)))  # usable as a key


@pytest.mark.parametrize(
    "kw, err",
    [
        ({"mode": "routr"}, "zenoh mode must be one of"),
        ({"connect": ("",)}, "endpoints must be non-empty strings"),
        ({"prefix": "/"}, "prefix must be a non-empty"),
    ],
)
def test_bad_options_are_refused_when_made(kw, err):
    with pytest.raises(ValueError, match=err):
        ZenohOptions(**kw)
    with pytest.raises(TypeError, match="multicast must be True, False or None"):
        ZenohOptions(multicast="yes")


def test_the_old_keywords_build_the_same_options():
    assert zenoh_options() == ZenohOptions()
    got = zenoh_options(zenoh_mode="client", zenoh_prefix="lab", zenoh_config="z.json5", zenoh_multicast=False)
    assert got == ZenohOptions(mode="client", prefix="lab", config_file="z.json5", multicast=False)
    given = ZenohOptions(mode="client")
    assert zenoh_options(given) is given
    with pytest.raises(ValueError, match=r"pass zenoh=ZenohOptions\(...\) or zenoh_mode=, zenoh_config=, not both"):
        zenoh_options(given, zenoh_mode="peer", zenoh_config="x")
    with pytest.raises(TypeError, match="takes a ZenohOptions"):
        zenoh_options({"mode": "client"})


def test_both_forms_at_once_are_refused_before_any_connection():
    # nothing listens on that port: the error comes from the arguments, not the network
    for call in (
        lambda: PolicyClient("zenoh:tcp/127.0.0.1:9", zenoh=ZenohOptions(), zenoh_mode="client"),
        lambda: list_models("zenoh:tcp/127.0.0.1:9", zenoh=ZenohOptions(), zenoh_prefix="x"),
    ):
        with pytest.raises(ValueError, match="not both"):
            call()
    with pytest.raises(ValueError, match="name them once"):
        connect("zenoh:tcp/127.0.0.1:9", zenoh=ZenohOptions(connect=("tcp/127.0.0.1:8",)))


def test_api_key_resolution(monkeypatch):
    monkeypatch.delenv("RNRDP_API_KEY", raising=False)
    assert resolve_api_key(None) is None
    monkeypatch.setenv("RNRDP_API_KEY", "env-key")
    assert resolve_api_key(None) == "env-key" and resolve_api_key("given") == "given"
    monkeypatch.setenv("RNRDP_API_KEY", "")
    assert resolve_api_key(None) is None
    with pytest.raises(ValueError, match="whitespace") as ei:
        resolve_api_key("has space")
    assert "has space" not in str(ei.value)  # never echoed


def test_options_reach_a_real_server(server, obs_seq, reference):
    """The endpoints in ZenohOptions instead of the server string; the same actions as
    the keyword form; a wrong prefix finds no server."""
    ep = server.zenoh[len("zenoh:"):]
    opts = ZenohOptions(connect=(ep,))
    assert [m["name"] for m in list_models("zenoh", zenoh=opts)] == ["cli-rnrdp"]
    obs = obs_seq(3, seed=7)
    with PolicyClient("zenoh", seed=11, zenoh=opts) as pc:
        assert pc.zenoh == opts and pc.transport.url == f"zenoh:{ep}"
        got = np.stack([pc.act(o) for o in obs])
    np.testing.assert_allclose(got, reference(11, obs), **TOL)
    with PolicyClient(server.zenoh, seed=11, zenoh_multicast=False) as pc:
        assert pc.zenoh == ZenohOptions(multicast=False)
        np.testing.assert_allclose(np.stack([pc.act(o) for o in obs]), got, **TOL)
    t0 = time.monotonic()
    with pytest.raises(ServerUnavailable, match="no rnrdp server answered 'elsewhere/"):
        PolicyClient(server.zenoh, timeout_s=1.0, zenoh=ZenohOptions(prefix="elsewhere"))
    assert time.monotonic() - t0 < 5
