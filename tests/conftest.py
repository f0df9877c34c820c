"""Session-wide settings every test directory needs before anything is imported, and the
test tiers.

Every collected test gets exactly one tier marker, so ``pytest -m unit`` (what
``scripts/test.sh --fast`` runs) needs nothing beyond the main environment:

- ``unit``: in process, no simulator, no server process, no Zenoh session;
- ``integration``: a real ``rnrdp-serve`` / uvicorn / Zenoh peer, ``torchrun`` or another
  long-running process of the project's own, or an in-process test too slow for the unit
  tier (a training to a learned outcome, torch.compile: listed in :data:`OVERRIDES`);
- ``sim``: a simulator (Adroit through MuJoCo, ManiSkill2/3 through sapien), with or
  without a server;
- ``deploy``: ``tests/deploy/``, the shipped deployment files (systemd, nginx, Zenoh TLS).

A tier marker written on a test wins.  Otherwise the tier is read from where a test lives and
which fixtures it uses (a fixture that starts a server makes every test that needs it
``integration``), so test files need no markers.  Where that rule is wrong (a test starts
its server or simulator in its own body) an entry in :data:`OVERRIDES` says so;
``tests/test_tiers.py`` checks that every test ends with one tier and that no entry here has
gone stale.  Under ``-m unit`` the files and folders that the table gives wholly to another
tier are not collected at all.
"""

from __future__ import annotations

import os

import pytest

# MuJoCo picks its GL backend when ``mujoco`` is first imported, whichever test module does
# it first; the Adroit camera tests render offscreen, headless, so EGL (rnrdp_sim's default).
os.environ.setdefault("MUJOCO_GL", "egl")
# rnrdp_server.testing.ServerProcess: servers run fp32 unless a test names a precision (the
# bf16 sweep of --precision auto costs seconds per start; tests/server/test_precision.py runs it)
os.environ.setdefault("RNRDP_TEST_SERVER_DEFAULTS", "--precision fp32")

TIERS = ("unit", "integration", "sim", "deploy")

# Fixtures named by where they are defined (a conftest's folder, or a test file) and name:
# two files' ``zs`` or ``server`` are different fixtures, and a parametrize argument that
# happens to share a name is no fixture at all.
SERVER_FIXTURES = {
    # a real rnrdp-serve subprocess (HTTP, Zenoh or both)
    "tests/server::server",
    "tests/client::server",
    "tests/client::make_server",
    "tests/client::server_args",  # only tests that start their own server ask for its argv
    "tests/sim_clients::server",
    "tests/client/test_client.py::slow_server",
    "tests/server/test_auth.py::keyed",
    "tests/server/test_bounded_inputs.py::bounded",
    "tests/server/test_drain_hole.py::drainable",
    "tests/server/test_limits.py::slow",
    "tests/server/test_precision.py::bf16_server",
    "tests/server/test_precision.py::default_server",
    "tests/server/test_replicas.py::router",
    "tests/server/test_schema_fuzz.py::target",
    "tests/server/test_visual.py::vserver",
    "tests/sim_clients/test_visual_client.py::state_server",
    "tests/sim_clients/test_visual_client.py::visual_server",
    "tests/sim_clients/ms2/test_ms2_e2e.py::server",
    # a real HTTP/1.1 server thread on loopback
    "tests/client/test_http11.py::http_server",
}
SIM_FIXTURES = {
    # an Adroit (MuJoCo) or ManiSkill (sapien) environment, or data recorded from one
    "tests/rnrdp/data/test_data_maniskill.py::recorded",
    "tests/rnrdp/data/test_data_minari.py::dataset",
    "tests/server/test_visual.py::door_frames",
    "tests/sim_clients/test_cameras.py::door",
    "tests/sim_clients::relocate",
    "tests/sim_clients/test_visual_client.py::door_rgbd",
    "tests/sim_clients/demos/test_adroit_door_obs.py::env",
    "tests/sim_clients/demos/test_adroit_visual.py::written",
    "tests/sim_clients/demos/test_learnability.py::demos_root",
    "tests/sim_clients/demos/test_maniskill_visual.py::replayed",
    "tests/sim_clients/ms2/test_ms2_e2e.py::demos",
    "tests/sim_clients/ms2/test_ms2_e2e.py::assets",
}

# Where the fixture rule is wrong: node-id prefixes (a folder ending in "/", a file, a test, or
# one parametrization of a test) and their tier; the longest matching prefix wins.
OVERRIDES = {
    "tests/deploy/": "deploy",
    # simulators driven in the test body, or by the CLIs the tests run
    "tests/sim_clients/ms2/": "sim",
    "tests/sim_clients/demos/": "sim",
    "tests/sim_clients/demos/test_lerobot_export.py": "unit",  # writes and reads files, no simulator
    "tests/sim_clients/test_e2e.py": "sim",
    "tests/sim_clients/test_used_by.py": "sim",
    "tests/sim_clients/test_faults.py": "sim",
    "tests/sim_clients/test_inprocess.py": "sim",
    "tests/sim_clients/test_visual_client.py": "sim",
    "tests/sim_clients/test_ms3_experts.py": "sim",
    "tests/sim_clients/test_cameras.py::test_maniskill_rgbd_observation": "sim",
    "tests/sim_clients/test_units.py::test_adroit_env_real_dims_and_lengths": "sim",
    "tests/sim_clients/test_units.py::test_run_episodes_concurrent_deterministic_seeds": "sim",
    "tests/sim_clients/test_units.py::test_run_episodes_resetless_client_gets_one_session_per_episode": "sim",
    "tests/rnrdp/data/test_data_maniskill.py::test_dict_obs_is_refused_with_replay_hint": "sim",
    "tests/checkpoints/test_shipped.py::test_short_episode_through_the_server": "sim",
    "tests/checkpoints/test_shipped.py::test_visual_pair_short_episode_through_the_server": "sim",
    "tests/test_pipeline.py": "sim",
    # servers, routers, Zenoh sessions or torchrun started in the test body
    "tests/client/test_faults.py": "integration",
    "tests/server/test_replicas.py": "integration",
    "tests/server/test_restarts.py": "integration",
    "tests/server/test_execution.py": "integration",
    "tests/server/test_rolling_upgrade.py": "integration",
    "tests/bench/": "integration",
    "tests/rnrdp/train/test_distributed.py": "integration",
    "tests/server/test_auth.py::test_sighup_rereads_the_keys_file": "integration",
    "tests/server/test_auth.py::test_sighup_rereads_the_keys_file_of_a_zenoh_only_server": "integration",
    "tests/server/test_cli_and_engine.py::test_serve_device_cuda_on_a_cpu_torch_exits_in_one_line": "integration",
    "tests/server/test_http_api.py::test_dp_action_horizon_served_side_by_side": "integration",
    "tests/server/test_server_config.py::test_a_server_started_from_a_config": "integration",
    "tests/server/test_zenoh.py::test_zenoh_no_inline_hands_every_act_to_the_worker": "integration",
    "tests/server/test_zenoh.py::test_zenoh_client_mode_through_a_router": "integration",
    "tests/server/test_zenoh.py::test_zenoh_unreachable_server_is_reported": "integration",
    # pip builds and installs the client package into a folder, then runs it beside a server
    "tests/client/test_install.py": "integration",
    # in process but too slow for the unit tier's two minutes (2-30 s of CPU each): a
    # 500-iteration training to a learned outcome, torch.compile, the bf16 check's sweeps, and
    # served-model loading (which compiles and runs that check on every network it loads)
    "tests/rnrdp/train/test_multimodal.py": "integration",
    "tests/rnrdp/test_rtc.py::test_guidance_reduces_the_prefix_mismatch_of_a_trained_dp": "integration",
    "tests/rnrdp/test_precision.py::test_auto_measures_a_sweep_and_picks_its_threshold": "integration",
    "tests/rnrdp/test_vision.py::test_bf16_serving_check_runs_on_a_visual_policy": "integration",
    "tests/server/test_loading.py::test_one_file_one_network_however_many_models": "integration",
    "tests/server/test_loading.py::test_served_models_act_like_the_checkpoint_loaded_directly": "integration",
    "tests/server/test_loading.py::test_a_spec_that_cannot_be_served_is_one_spec_error": "integration",
    "tests/server/test_precision.py::test_load_models_checks_each_network_once_and_shares_the_choice": "integration",
    "tests/rnrdp/test_policy.py::test_compiled_policy_gives_the_modules_actions": "integration",
    "tests/server/test_cli_and_engine.py::test_load_models_names_and_shared_network": "integration",
    "tests/rnrdp/test_precision.py::test_bf16_actions_pass_the_check_and_are_batch_independent[True-rnrdp]": "integration",
    "tests/rnrdp/test_precision.py::test_bf16_actions_pass_the_check_and_are_batch_independent[True-dp]": "integration",
}


def _fixture_ids(item: pytest.Item) -> set[str]:
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return set()
    return {f"{defs[-1].baseid}::{name}" for name, defs in info.name2fixturedefs.items() if defs and defs[-1].baseid}


def _covers(prefix: str, nodeid: str) -> bool:
    if prefix.endswith("/"):
        return nodeid.startswith(prefix)
    return nodeid == prefix or nodeid.startswith((prefix + "::", prefix + "["))


def _override(nodeid: str) -> str | None:
    hits = [p for p in OVERRIDES if _covers(p, nodeid)]
    return OVERRIDES[max(hits, key=len)] if hits else None


def tier_of(item: pytest.Item) -> str:
    """The one tier of a collected test (see the module docstring)."""
    tier = _override(item.nodeid)
    if tier:
        return tier
    fixtures = _fixture_ids(item)
    if fixtures & SIM_FIXTURES:
        return "sim"
    if fixtures & SERVER_FIXTURES:
        return "integration"
    return "unit"


def tiers_marked(item: pytest.Item) -> list[str]:
    """The tier markers a test carries (its own, its class's or module's, and the rule's)."""
    return [name for name in TIERS if item.get_closest_marker(name)]


def pytest_ignore_collect(collection_path, config: pytest.Config) -> bool | None:
    """Under ``-m unit`` alone (``scripts/test.sh --fast``), a file or folder the table gives
    wholly to another tier is not even imported: its simulators' and servers' imports are
    seconds of the unit tier's two minutes."""
    if config.getoption("markexpr", "") != "unit":
        return None
    try:
        rel = collection_path.relative_to(config.rootpath).as_posix()
    except ValueError:
        return None
    tier = OVERRIDES.get(rel + "/" if collection_path.is_dir() else rel)
    return True if tier not in (None, "unit") else None


# tryfirst: before ``-m`` deselects anything, so every collected test is checked
@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        # a test file may still mark a test itself; then the rule above stays out of it
        if not tiers_marked(item):
            item.add_marker(getattr(pytest.mark, tier_of(item)))
    wrong = [f"{item.nodeid} ({', '.join(tiers_marked(item))})" for item in items if len(tiers_marked(item)) != 1]
    if wrong:
        raise pytest.UsageError(f"tests with more than one tier marker ({'/'.join(TIERS)}): {'; '.join(wrong)}")
