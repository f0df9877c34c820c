"""``rnrdp-client``'s own messages: the --list-models table and a --server without a scheme
(issue 12).  No server or simulator is started."""

from __future__ import annotations

import pytest

import rnrdp_client
from rnrdp_sim.cli import EXIT_USAGE, main

MODELS = [
    {"name": "relocate-rnrdp", "kind": "rnrdp", "env_id": "AdroitHandRelocate-v1", "control_mode": None, "obs_dim": 39,
     "action_dim": 30, "nfe_per_action": 1, "sampler": None, "buffer_size": 84,
     "replicas": ["gpu1", "gpu2"]},
    {"name": "door-dp-ddpm", "kind": "dp", "env_id": "AdroitHandDoor-v1", "control_mode": None, "obs_dim": 39,
     "action_dim": 28, "nfe_per_action": 12.5, "sampler": "ddpm"},
    {"name": "stackcube-dp-ddim8", "kind": "dp", "env_id": "StackCube-v1", "control_mode": "pd_ee_delta_pos",
     "obs_dim": 48, "action_dim": 4, "nfe_per_action": 1.0, "sampler": "ddim8"},
]


def test_list_models_prints_a_table(monkeypatch, capsys):
    seen = []
    monkeypatch.setattr(rnrdp_client, "list_models", lambda server, **kw: seen.append(server) or MODELS)
    assert main(["--list-models", "--server", "http://127.0.0.1:9"]) == 0
    assert seen == ["http://127.0.0.1:9"]
    lines = capsys.readouterr().out.rstrip("\n").splitlines()
    assert lines[0].split() == ["model", "kind", "env", "id", "control", "mode", "obs/act", "NFE/action", "sampler", "replicas"]
    assert set(lines[1].replace(" ", "")) == {"-"}
    assert [x.split() for x in lines[2:]] == [
        ["relocate-rnrdp", "rnrdp", "AdroitHandRelocate-v1", "-", "39/30", "1", "-", "gpu1,gpu2"],
        ["door-dp-ddpm", "dp", "AdroitHandDoor-v1", "-", "39/28", "12.5", "ddpm", "-"],
        ["stackcube-dp-ddim8", "dp", "StackCube-v1", "pd_ee_delta_pos", "48/4", "1", "ddim8", "-"],
    ]
    assert not any(c in "".join(lines) for c in "{}'")  # no dict reprs
    col = lines[0].index("NFE/action")  # the columns line up under their headers
    assert [line[col:].split()[0] for line in lines[2:]] == ["1", "12.5", "1"]


@pytest.mark.parametrize("argv", [["--list-models"], ["--env", "Relocate", "--episodes", "1"]], ids=["list", "run"])
def test_a_server_without_a_scheme_is_one_line(argv, capsys):
    assert main([*argv, "--server", "127.0.0.1:28000"]) == EXIT_USAGE
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("rnrdp-client: --server: server '127.0.0.1:28000' has no scheme")
    assert "http://127.0.0.1:28000" in err and "zenoh:" in err


def test_list_models_json_prints_json(monkeypatch, capsys):
    import json

    monkeypatch.setattr(rnrdp_client, "list_models", lambda server, **kw: MODELS)
    assert main(["--list-models", "--json", "--server", "http://127.0.0.1:9"]) == 0
    assert json.loads(capsys.readouterr().out) == MODELS
    assert main(["--list-models", "--json", "x.json", "--server", "http://127.0.0.1:9"]) == EXIT_USAGE
    assert "it takes no PATH" in capsys.readouterr().err


def test_debug_adds_the_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["--compare", str(bad)]) == EXIT_USAGE
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-client: cannot compare: ") and "\n" not in err and "Traceback" not in err
    assert main(["--compare", str(bad), "--debug"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.startswith("Traceback (most recent call last):") and "ValueError" in err
    assert err.strip().splitlines()[-1].startswith("rnrdp-client: cannot compare: ")
