"""``rnrdp-client``'s own messages and command lines: the models table, a --server without a
scheme (issue 12), the subcommands and the flat form from before them (issue 24).  No server
or simulator is started."""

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


# ---------------------------------------------------------------------------- subcommands (issue 24)

SUBCOMMAND_OPTIONS = {
    "run": ["--env", "--server", "--rate", "--obs", "--sessions", "--retry-s"],
    "compare": ["REPORT", "--png"],
    "models": ["--server", "--json", "--zenoh-mode"],
    "eval": ["--ckpt", "--init", "--json", "--episodes"],
}


@pytest.mark.parametrize("name", list(SUBCOMMAND_OPTIONS))
def test_each_subcommand_has_its_own_help(name, capsys):
    assert main([name, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: rnrdp-client {name} ")
    for opt in SUBCOMMAND_OPTIONS[name]:
        assert opt in out, (name, opt)
    others = {"run": "--ckpt", "compare": "--server", "models": "--episodes", "eval": "--sessions"}
    assert others[name] not in out  # each subcommand shows only its own options


def test_top_level_help_lists_the_subcommands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in SUBCOMMAND_OPTIONS) and "flat form" in out


@pytest.mark.parametrize("argv, want", [
    (["run", "--env", "Relocate", "--episodes", "0"], "--episodes must be >= 1"),
    (["run", "--env", "Relocate", "--retry-s", "nan"], "--retry-s must be >= 0"),
    (["run", "--env", "Relocate", "--realtime", "--rate", "10", "-5"], "--rate values must be > 0"),
    (["run", "--env", "Door", "--obs", "rgb", "--size", "4"], "--size must be in [8, 1024] pixels"),
    (["run", "--env", "Relocate", "--sessions", "two"], "argument --sessions: invalid int value: 'two'"),
    (["run", "--env", "Relocate", "--rate", "10"], "--rate needs --realtime"),
    (["run", "--env", "Door", "--size", "84"], "--camera and --size go with --obs rgb|rgbd"),
    (["run", "--episodes", "1"], "the following arguments are required: --env"),
    (["eval", "--episodes", "1"], "the following arguments are required: --ckpt"),
    (["eval", "--ckpt", "x.pt", "--init", "later"], "argument --init: invalid choice: 'later'"),
    (["models", "--zenoh-mode", "router"], "argument --zenoh-mode: invalid choice: 'router'"),
    (["compare"], "the following arguments are required: REPORT"),
    (["--png", "x.png"], "--png goes with --compare"),
    (["--init", "noise", "--env", "Door"], "--init goes with --ckpt"),
    (["--server", "http://127.0.0.1:9"], "--env is required (or --compare / --list-models / --ckpt)"),
    (["--env", "Relocate", "--max-steps", "0"], "--max-steps must be >= 1"),
    ([], "choose a subcommand: run, compare, models, eval"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_usage_errors_are_one_line_with_exit_2(argv, want, capsys):
    assert main(argv) == EXIT_USAGE
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rnrdp-client: "), lines
    assert want in lines[0] and "Traceback" not in lines[0]


def test_the_installed_script_exits_2_on_a_validator_error():
    import subprocess
    import sys
    from pathlib import Path

    exe = Path(sys.executable).with_name("rnrdp-client")
    r = subprocess.run([str(exe), "run", "--env", "Relocate", "--episodes", "-3"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == "rnrdp-client: --episodes must be >= 1; see rnrdp-client run --help"


# The flat command lines of scripts/, README and the tests, and the subcommand line each means.
FLAT_AND_NEW = [
    (["--env", "Relocate", "--server", "zenoh:tcp/127.0.0.1:7447", "--episodes", "100", "--sessions", "8"],
     ["run", "--env", "Relocate", "--server", "zenoh:tcp/127.0.0.1:7447", "--episodes", "100", "--sessions", "8"]),
    (["--env", "StackCube", "--realtime", "--rate", "5", "10", "20", "--out", "runs/sc-rt", "--api-key", "k1"],
     ["run", "--env", "StackCube", "--realtime", "--rate", "5", "10", "20", "--out", "runs/sc-rt", "--api-key", "k1"]),
    (["--env", "Door", "--obs", "rgb", "--camera", "vil_camera", "--size", "84", "--no-plots", "--wait", "spin"],
     ["run", "--env", "Door", "--obs", "rgb", "--camera", "vil_camera", "--size", "84", "--no-plots", "--wait", "spin"]),
    (["--compare", "runs/a", "runs/b/report.json", "--png", "c.png"],
     ["compare", "runs/a", "runs/b/report.json", "--png", "c.png"]),
    (["--list-models", "--server", "http://h:1", "--json", "--zenoh-mode", "client"],
     ["models", "--server", "http://h:1", "--json", "--zenoh-mode", "client"]),
    (["--ckpt", "relocate-dp.pt:ddim8", "--env", "Relocate", "--episodes", "50", "--seed", "1000", "--init", "noise",
      "--json", "out.json", "--no-progress"],
     ["eval", "--ckpt", "relocate-dp.pt:ddim8", "--env", "Relocate", "--episodes", "50", "--seed", "1000", "--init",
      "noise", "--json", "out.json", "--no-progress"]),
    (["--ckpt", "door-rgb.pt", "--json"], ["eval", "--ckpt", "door-rgb.pt", "--json"]),
]


@pytest.mark.parametrize("flat, new", FLAT_AND_NEW, ids=lambda v: v[0])
def test_a_flat_line_means_the_same_as_its_subcommand(flat, new):
    from rnrdp_sim.cli import _parse, build_parser

    name, old = _parse(flat)
    name2, now = _parse(new)
    assert name == name2 == new[0]
    # every value the subcommand reads is the same either way
    dests = {a.dest for a in build_parser()[1][name]._actions if a.dest != "help"}
    assert dests and all(getattr(old, d) == getattr(now, d) for d in dests), {
        d: (getattr(old, d), getattr(now, d)) for d in dests if getattr(old, d) != getattr(now, d)}


def test_the_flat_form_takes_every_subcommand_option():
    from rnrdp_sim.cli import build_parser, legacy

    flat = set(legacy.build_parser()._option_string_actions)
    for name, p in build_parser()[1].items():
        missing = set(p._option_string_actions) - flat
        assert not missing, (name, missing)


def test_models_prints_the_same_table_as_the_flat_list_models(monkeypatch, capsys):
    monkeypatch.setattr(rnrdp_client, "list_models", lambda server, **kw: MODELS)
    assert main(["--list-models", "--server", "http://127.0.0.1:9"]) == 0
    flat = capsys.readouterr().out
    assert main(["models", "--server", "http://127.0.0.1:9"]) == 0
    assert capsys.readouterr().out == flat and "relocate-rnrdp" in flat
    assert main(["models", "--server", "http://127.0.0.1:9", "--json"]) == 0
    import json

    assert json.loads(capsys.readouterr().out) == MODELS


def test_compare_of_real_reports_matches_the_flat_form(tmp_path, capsys):
    from rnrdp_sim.metrics import EpisodeResult, StepRecord
    from rnrdp_sim.report import RateRun, build_report, write_outputs

    def report(name, successes):
        eps = [EpisodeResult(index=i, seed=i, session=0, success=i < successes, ret=1.0, length=3, terminated=False,
                             steps=[StepRecord(t=t, rtt_ms=2.0 + t, queue_ms=0.1, compute_ms=1.0, nfe=1.0,
                                               deadline_met=True) for t in range(3)])
               for i in range(4)]
        runs = [RateRun(rate_hz=100.0, deadline_ms=10.0, episodes=eps, wall_s=1.0)]
        rep = build_report(env={"env_id": "AdroitHandRelocate-v1", "name": "Relocate", "control_hz": 100.0},
                           model={"name": name, "kind": "rnrdp"}, server="http://127.0.0.1:1", mode="sync", runs=runs,
                           settings={})
        write_outputs(rep, runs, tmp_path / name, plots=False)
        return tmp_path / name

    a, b = report("a", 1), report("b", 3)
    assert main(["--compare", str(a), str(b / "report.json")]) == 0
    flat = capsys.readouterr().out
    assert main(["compare", str(a), str(b / "report.json")]) == 0
    assert capsys.readouterr().out == flat
    assert "25% [" in flat and "75% [" in flat  # the two success rates, side by side
