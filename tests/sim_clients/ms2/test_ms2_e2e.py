"""ManiSkill2 end to end: .venv-ms2's interpreter against a real ``rnrdp-serve`` from this venv.

StackCube-v0 runs on ManiSkill2's own scene; TurnFaucet and PushChair on the project's
stand-in assets.  Every simulator command runs as a subprocess of ``.venv-ms2/bin``
(sapien 2 cannot share this venv's sapien 3); the tests are skipped, saying why, only
when ``scripts/setup-ms2.sh`` has not made that venv.  Episodes are short so that the
file stays near a minute and a half on 2 cores.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from conftest import ROOT, sim_env, start_server  # noqa: E402

MS2_BIN = ROOT / ".venv-ms2" / "bin"
BIN = Path(sys.executable).parent
PNG_SIG = b"\x89PNG\r\n\x1a\n"

pytestmark = pytest.mark.skipif(
    not (MS2_BIN / "rnrdp-client").exists(),
    reason=".venv-ms2 is absent: run scripts/setup-ms2.sh (scripts/test.sh does) to test ManiSkill2",
)


def ms2_env(**extra: str) -> dict[str, str]:
    env = sim_env()
    env.pop("VK_INSTANCE_LAYERS", None)
    env.pop("VK_LAYER_PATH", None)
    env.update(extra)
    return env


def ms2(tool: str, args: list[str], *, env: dict | None = None, timeout: float = 180.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(MS2_BIN / tool), *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout, env=env or ms2_env())


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ms2-assets")
    r = ms2("rnrdp-demos", ["ms2-assets", "--out", str(out)])
    assert r.returncode == 0, r.stderr[-2000:]
    assert "stand-in assets" in r.stdout
    return out


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    """Three StackCube-v0 demos from the scripted expert, in ManiSkill's layout."""
    out = tmp_path_factory.mktemp("sc0-demos")
    r = ms2("rnrdp-demos", ["ms2", "--env", "StackCube-v0", "--n", "3", "--max-attempts", "6",
                            "--out", str(out), "--no-progress"])
    assert r.returncode == 0, r.stderr[-2000:]
    return out / "trajectory.h5"


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory, demos) -> Path:
    """StackCube-v0 trained (tiny, a few iterations) by rnrdp-train on the expert's demos;
    random-weight TurnFaucet / PushChair checkpoints with the live envs' dims."""
    out = tmp_path_factory.mktemp("ms2-ckpts")
    subprocess.run([str(BIN / "rnrdp-train"), "--data", str(demos), "--task", "StackCube-v0", "--policy", "rnrdp",
                    "--out", str(out / "sc0.pt"), "--iters", "4", "--batch-size", "8", "--device", "cpu", "-f", "8",
                    "--down-dims", "16,32,64", "--step-embed-dim", "16", "--warmup-steps", "2", "--no-progress"],
                   check=True, capture_output=True, cwd=ROOT, timeout=300, env=sim_env())
    # mani-skill2 0.5.3's TurnFaucet-v0 state is 40-dim (the paper's table says 43)
    subprocess.run([sys.executable, str(ROOT / "tests" / "sim_clients" / "make_ckpts.py"), str(out),
                    "tf=TurnFaucet:rnrdp:40:7", "pc=PushChair:dp"],
                   check=True, capture_output=True, cwd=ROOT, timeout=120, env=sim_env())
    return out


@pytest.fixture(scope="module")
def server(ckpts):
    srv = start_server({"sc0": ckpts / "sc0.pt", "tf": ckpts / "tf.pt", "pc": ckpts / "pc.pt"})
    yield srv
    srv.stop()


def test_setup_check_creates_a_sapien2_renderer():
    r = ms2("python", ["-m", "rnrdp_sim.ms2_vulkan"], timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "sapien 2 renderer created" in r.stdout


def test_layer_lists_the_extension_to_vulkaninfo():
    layer = ROOT / ".venv-ms2" / "share" / "rnrdp" / "vk-layer"
    r = subprocess.run(["vulkaninfo"], capture_output=True, text=True, timeout=60,
                       env=ms2_env(VK_LAYER_PATH=str(layer),
                                   VK_INSTANCE_LAYERS="VK_LAYER_RNRDP_fake_external_semaphore_fd"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "VK_LAYER_RNRDP_fake_external_semaphore_fd" in r.stdout
    devices = r.stdout.split("Device Extensions", 1)[1]
    assert "VK_KHR_external_semaphore_fd" in devices


def test_demos_are_read_by_the_loader(demos):
    from rnrdp.data import load_demos

    d = load_demos(demos)
    assert len(d.episodes) == 3
    assert d.episodes[0].obs.shape[1] == 55 and d.episodes[0].actions.shape[1] == 4
    meta = json.loads(demos.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == "StackCube-v0"
    assert meta["env_info"]["env_kwargs"]["control_mode"] == "pd_ee_delta_pos"
    assert meta["rnrdp_expert"]["successes"] == 3 and meta["rnrdp_expert"]["attempts"] <= 6


def test_stackcube_v0_lockstep_and_realtime(server, tmp_path):
    out = tmp_path / "sync"
    r = ms2("rnrdp-client", ["--env", "StackCube-v0", "--server", server.http, "--episodes", "1",
                             "--max-steps", "20", "--out", str(out), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["env"]["env_id"] == "StackCube-v0" and rep["env"]["obs_dim"] == 55 and rep["env"]["action_dim"] == 4
    assert rep["env"]["control_mode"] == "pd_ee_delta_pos" and "assets" not in rep["env"]
    assert rep["runs"][0]["episodes"][0]["length"] == 20
    for png in ("latency_timeline.png", "latency_cdf.png"):
        assert (out / png).read_bytes()[:8] == PNG_SIG

    out = tmp_path / "rt"
    r = ms2("rnrdp-client", ["--env", "StackCube-v0", "--server", server.http, "--episodes", "1", "--max-steps", "10",
                             "--realtime", "--rate", "10", "20", "--out", str(out), "--no-progress"])
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["mode"] == "realtime" and [x["rate_hz"] for x in rep["runs"]] == [10.0, 20.0]
    assert (out / "success_vs_rate.png").read_bytes()[:8] == PNG_SIG


@pytest.mark.parametrize("env_name,model,obs,act", [("TurnFaucet", "tf", 40, 7), ("PushChair", "pc", 131, 20)])
def test_standin_episode(server, assets, tmp_path, env_name, model, obs, act):
    out = tmp_path / env_name
    r = ms2("rnrdp-client", ["--env", env_name, "--server", server.http, "--model", model, "--episodes", "1",
                             "--max-steps", "15", "--out", str(out), "--no-progress"],
            env=ms2_env(MS2_ASSET_DIR=str(assets)))
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"assets: stand-in assets for {'TurnFaucet-v0' if model == 'tf' else 'PushChair-v1'}" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["env"]["assets"] == "stand-in assets" and rep["env"]["name"] == f"{env_name} (stand-in assets)"
    assert rep["env"]["obs_dim"] == obs and rep["env"]["action_dim"] == act
    assert rep["runs"][0]["episodes"][0]["length"] == 15


def test_checkpoint_of_another_env_is_refused(server):
    r = ms2("rnrdp-client", ["--env", "StackCube-v0", "--server", server.http, "--model", "tf", "--episodes", "1"])
    assert r.returncode == 4, r.stderr[-2000:]
    assert "TurnFaucet-v0" in r.stderr and "Traceback" not in r.stderr


def test_experts_succeed_on_a_few_seeds(assets, tmp_path):
    # StackCube-v0 is asserted by the demos fixture (3 of at most 6); here the faucet expert
    # on the stand-ins: 2 successes in at most 5 seeds (it has 70% on 10).
    r = ms2("rnrdp-demos", ["ms2", "--env", "TurnFaucet", "--n", "2", "--max-attempts", "5", "--out",
                            str(tmp_path / "tf"), "--no-progress"], env=ms2_env(MS2_ASSET_DIR=str(assets)))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "scripted expert on stand-in assets: 2/" in r.stderr
    meta = json.loads((tmp_path / "tf" / "trajectory.json").read_text())
    assert meta["rnrdp_assets"] == "stand-in assets"


def test_missing_assets_are_explained(server, tmp_path):
    r = ms2("rnrdp-client", ["--env", "PushChair", "--server", server.http, "--episodes", "1"],
            env=ms2_env(MS2_ASSET_DIR=str(tmp_path / "empty"), RNRDP_MS2_STANDINS="0"))  # no stand-in cache
    assert r.returncode == 3, r.stderr[-2000:]
    assert "PartNet-Mobility models are missing" in r.stderr and "rnrdp-demos ms2-assets" in r.stderr
    assert "partnet_mobility_chair" in r.stderr and "Traceback" not in r.stderr


def test_missing_vulkan_driver_is_explained(server):
    r = ms2("rnrdp-client", ["--env", "StackCube-v0", "--server", server.http, "--episodes", "1"],
            env=ms2_env(VK_ICD_FILENAMES="/nonexistent/none.json"))
    assert r.returncode == 3, r.stderr[-2000:]
    assert "needs a Vulkan device" in r.stderr and "setup-ms2.sh" in r.stderr
    assert "Traceback" not in r.stderr


def test_missing_layer_is_explained(server, tmp_path):
    probe = subprocess.run(["vulkaninfo"], capture_output=True, text=True, timeout=60)
    if "VK_KHR_external_semaphore_fd" in probe.stdout:
        pytest.skip("this Vulkan driver has VK_KHR_external_semaphore_fd: sapien 2 needs no layer here")
    r = ms2("rnrdp-client", ["--env", "StackCube-v0", "--server", server.http, "--episodes", "1"],
            env=ms2_env(RNRDP_MS2_VK_LAYER_DIR=str(tmp_path / "no-layer")))
    assert r.returncode == 3, r.stderr[-2000:]
    assert "VK_KHR_external_semaphore_fd" in r.stderr and "layer is not built" in r.stderr
    assert "setup-ms2.sh" in r.stderr and "Traceback" not in r.stderr
