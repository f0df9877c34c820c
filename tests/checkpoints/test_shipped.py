"""Every shipped checkpoint loads, carries the metadata the README promises, is small, and
drives a short real episode through rnrdp-serve."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rnrdp.checkpoint import load_checkpoint
from rnrdp_server.testing import ServerProcess

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
SHIPPED = {
    "stackcube-rnrdp": ("StackCube-v1", "pd_ee_delta_pos", "rnrdp", 48, 4),
    "stackcube-dp": ("StackCube-v1", "pd_ee_delta_pos", "dp", 48, 4),
    # RollBall-v1 (the scripted expert of rnrdp_sim.ms3_experts); DP executes the preset's T_a = 4
    "rollball-rnrdp": ("RollBall-v1", "pd_ee_delta_pos", "rnrdp", 44, 4),
    "rollball-dp": ("RollBall-v1", "pd_ee_delta_pos", "dp", 44, 4),
    # PushT-v1 (rnrdp_sim.ms3_experts.PushTExpert): panda_stick has no gripper, so 6 actions;
    # DP executes the paper's T_a = 1
    "pusht-rnrdp": ("PushT-v1", "pd_ee_delta_pose", "rnrdp", 31, 6),
    "pusht-dp": ("PushT-v1", "pd_ee_delta_pose", "dp", 31, 6),
    "relocate-rnrdp": ("AdroitHandRelocate-v1", None, "rnrdp", 39, 30),
    "relocate-dp": ("AdroitHandRelocate-v1", None, "dp", 39, 30),
    # the paper's other baselines, on Relocate: Streaming Diffusion Policy, and Consistency
    # Policy distilled from relocate-dp
    "relocate-sdp": ("AdroitHandRelocate-v1", None, "sdp", 39, 30),
    "relocate-cp": ("AdroitHandRelocate-v1", None, "cp", 39, 30),
    # DP-EDM (rnrdp.edm), 12000 iterations at UNet 64-128-256 (at 32-64-128 it cannot fit its
    # target: docs/results/2026-12-24-edm.md): the paper's last baseline
    "relocate-edm": ("AdroitHandRelocate-v1", None, "edm", 39, 30),
    "door-rnrdp": ("AdroitHandDoor-v1", None, "rnrdp", 39, 28),
    # the Relocate baselines on Door too (LANE=door-baselines), with their recipes
    "door-sdp": ("AdroitHandDoor-v1", None, "sdp", 39, 28),
    "door-edm": ("AdroitHandDoor-v1", None, "edm", 39, 28),
    "door-cp": ("AdroitHandDoor-v1", None, "cp", 39, 28),
    "door-dp": ("AdroitHandDoor-v1", None, "dp", 39, 28),
    "hammer-rnrdp": ("AdroitHandHammer-v1", None, "rnrdp", 46, 26),
    "hammer-dp": ("AdroitHandHammer-v1", None, "dp", 46, 26),
    # demos from the MPPI planner expert (rnrdp_sim.demos.adroit_pen)
    "pen-rnrdp": ("AdroitHandPen-v1", None, "rnrdp", 45, 24),
    "pen-dp": ("AdroitHandPen-v1", None, "dp", 45, 24),
    # the visual pair: 27 hand joint positions beside the camera frame
    "door-rgb-rnrdp": ("AdroitHandDoor-v1", None, "rnrdp", 27, 28),
    "door-rgb-dp": ("AdroitHandDoor-v1", None, "dp", 27, 28),
    # ManiSkill2 (served from .venv, driven from .venv-ms2); TurnFaucet-v0 is 40-dim in mani-skill2 0.5.3
    "stackcube-v0-rnrdp": ("StackCube-v0", "pd_ee_delta_pos", "rnrdp", 55, 4),
    "stackcube-v0-dp": ("StackCube-v0", "pd_ee_delta_pos", "dp", 55, 4),
    "turnfaucet-rnrdp": ("TurnFaucet-v0", "pd_ee_delta_pose", "rnrdp", 40, 7),
    "turnfaucet-dp": ("TurnFaucet-v0", "pd_ee_delta_pose", "dp", 40, 7),
    "pushchair-rnrdp": ("PushChair-v1", "base_pd_joint_vel_arm_pd_joint_vel", "rnrdp", 131, 20),
    "pushchair-dp": ("PushChair-v1", "base_pd_joint_vel_arm_pd_joint_vel", "dp", 131, 20),
}
MS2_CLIENT = ROOT / ".venv-ms2" / "bin" / "rnrdp-client"
ADROIT = ("relocate-rnrdp", "relocate-dp", "door-rnrdp", "door-dp", "hammer-rnrdp", "hammer-dp", "pen-rnrdp", "pen-dp")


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_metadata_size_and_provenance(name):
    path = ROOT / "checkpoints" / name
    # runtime/: rnrdp-serve --runtime's cached exports (git-ignored), made when one was run here
    files = [f for f in path.iterdir() if not (f.name == "runtime" and f.is_dir())]
    assert sorted(f.name for f in files) == ["config.json", "model.safetensors", "provenance.json"]
    assert sum(f.stat().st_size for f in files) <= 25 * 1024 * 1024
    ck = load_checkpoint(path)
    env_id, mode, kind, obs_dim, act_dim = SHIPPED[name]
    c = ck.config
    assert (c.env_id, c.control_mode, c.kind, c.obs_dim, c.action_dim) == (env_id, mode, kind, obs_dim, act_dim)
    assert ck.provenance["iterations"] >= 1000 and len(ck.provenance["data_sha256"]) == 64
    if kind in ("dp", "sdp", "cp", "edm"):
        t_a = {"rollball": 4, "pusht": 1}.get(name.split("-")[0], 8)
        assert (c.obs_horizon, c.pred_horizon, c.action_horizon) == (2, 16, t_a)


@pytest.mark.parametrize("name", ADROIT)
def test_adroit_recipe_is_recorded(name):
    """The Adroit pairs share one recipe (scripts/train-shipped.sh), the normaliser floor is
    in the checkpoint, and every RNR-DP carries its buffer-use measurement."""
    ck = load_checkpoint(ROOT / "checkpoints" / name)
    c, prov = ck.config, ck.provenance
    assert c.down_dims == (32, 64, 128) and c.full_res_skip and c.prediction_type == "sample"
    # one budget for both kinds and both tasks, 12000 iterations (at 4000: Relocate DP 80% /
    # RNR-DP 70%, Door 48% / 61%, over 400 seeds)
    assert prov["iterations"] == 12000
    assert prov["train_config"]["batch_size"] == 64
    assert ck.obs_normalizer.min_range == pytest.approx(0.02)
    if c.kind == "rnrdp":
        # f = 24 with min-SNR weighting for both: Relocate 67% (63% / 65% at f = 32 / 16, 54% for
        # f = 32 unweighted), Door 61% (56% for f = 56 unweighted) at this budget
        assert c.buffer_size == 24
        assert prov["train_config"]["loss_weight"] == "min-snr"
        bu = prov["buffer_use"]
        if name.startswith("pen"):
            # the planner's demos follow its warm-started plan more than the observation, and
            # the policy follows its buffer (ratio 4.9: docs/results/2026-12-25-pen.md)
            assert bu["buffer_change"] > bu["obs_change"] > 0
        else:
            # sample prediction: the action follows the observations far more than the buffer
            assert bu["obs_change"] > 5 * bu["buffer_change"] > 0


@pytest.mark.parametrize("name", ["stackcube-rnrdp", "stackcube-dp"])
def test_stackcube_recipe_is_the_lanes(name):
    """The StackCube-v1 pair predates the Adroit recipe; ``LANE=stackcube`` in
    scripts/train-shipped.sh trains its own: epsilon prediction, no full-resolution skip, no
    normaliser floor, 6000 iterations, RNR-DP f = 32."""
    ck = load_checkpoint(ROOT / "checkpoints" / name)
    c = ck.config
    assert (c.prediction_type, c.full_res_skip, c.down_dims) == ("epsilon", False, (32, 64, 128))
    assert ck.provenance["iterations"] == 6000 and ck.obs_normalizer.min_range is None
    assert c.kind == "dp" or c.buffer_size == 32
    lane = (ROOT / "scripts" / "train-shipped.sh").read_text().split('if [ "$LANE" = stackcube ]')[1].split("fi\n")[0]
    for flag in ("--prediction-type epsilon", "--no-full-res-skip", "--norm-min-range 0", "--iters 6000"):
        assert flag in lane, flag
    assert "stackcube-rnrdp \"$STACKCUBE\" StackCube rnrdp --buffer-size 32" in lane


@pytest.mark.parametrize("name", ["pushchair-rnrdp", "pushchair-dp"])
def test_pushchair_recipe_is_the_lanes(name):
    """``LANE=pushchair`` in scripts/train-shipped.sh trains the ManiSkill2 PushChair pair at
    the state recipe's 12000 iterations, RNR-DP at f = 56 with the min-SNR loss."""
    ck = load_checkpoint(ROOT / "checkpoints" / name)
    c, t = ck.config, ck.provenance["train_config"]
    assert (c.prediction_type, c.full_res_skip, c.down_dims) == ("sample", True, (32, 64, 128))
    assert ck.provenance["iterations"] == 12000 and t["batch_size"] == 64
    assert c.kind == "dp" or (c.buffer_size == 56 and t["loss_weight"] == "min-snr")
    lane = (ROOT / "scripts" / "train-shipped.sh").read_text().split('if [ "$LANE" = pushchair ]')[1].split("fi\n")[0]
    assert 'pushchair-rnrdp "$PUSHCHAIR" PushChair rnrdp --buffer-size 56 --loss-weight min-snr' in lane
    assert 'pushchair-dp "$PUSHCHAIR" PushChair dp' in lane
    assert "--iters" not in lane  # the default ITERS=12000


@pytest.mark.parametrize("task,env", [("relocate", "Relocate"), ("door", "Door"), ("hammer", "Hammer"), ("pen", "Pen"),
                                      ("stackcube", "StackCube"),
                                      ("rollball", "RollBall"), ("pusht", "PushT"),
                                      ("stackcube-v0", "StackCube-v0"), ("turnfaucet", "TurnFaucet"),
                                      ("pushchair", "PushChair")])
def test_short_episode_through_the_server(tmp_path, task, env):
    envvars = {**os.environ, "OMP_NUM_THREADS": "1"}
    client = str(BIN / "rnrdp-client")
    if "-v0" in task or task in ("turnfaucet", "pushchair"):
        if not MS2_CLIENT.exists():
            pytest.skip(".venv-ms2 is absent: run scripts/setup-ms2.sh")
        client = str(MS2_CLIENT)
        if task != "stackcube-v0":  # the project's stand-in assets, written fresh
            assets = tmp_path / "assets"
            subprocess.run([str(MS2_CLIENT.parent / "rnrdp-demos"), "ms2-assets", "--out", str(assets)],
                           check=True, capture_output=True, timeout=60)
            envvars["MS2_ASSET_DIR"] = str(assets)
    args = ["--ckpt", str(ROOT / "checkpoints" / f"{task}-rnrdp"), "--ckpt", str(ROOT / "checkpoints" / f"{task}-dp"),
            "--dp-samplers", "ddim8", "--http", "127.0.0.1:0"]
    with ServerProcess(args, env=envvars) as srv:
        for model in (f"{task}-rnrdp", f"{task}-dp-ddim8"):
            out = tmp_path / model
            r = subprocess.run(
                [client, "--env", env, "--server", srv.http, "--model", model, "--episodes", "1",
                 "--max-steps", "12", "--out", str(out), "--no-progress", "--no-plots"],
                capture_output=True, text=True, timeout=300, env=envvars,
            )
            assert r.returncode == 0, r.stderr[-3000:]
            rep = json.loads((out / "report.json").read_text())
            assert rep["model"]["name"] == model and rep["latency_ms"]["n"] == 12


@pytest.mark.parametrize("task", ["relocate", "door"])
def test_baselines_recipe_and_teacher_are_recorded(task):
    """SDP and DP-EDM train with the Adroit recipe at the same budget as the pair; CP is distilled from
    the shipped <task>-edm (the digest of its weights is the teacher's) and keeps its
    network, windows and normalisers."""
    import torch

    from rnrdp.policy import build_model
    from rnrdp.train.loop import weights_digest

    sdp, cp, dp, edm = (load_checkpoint(ROOT / "checkpoints" / f"{task}-{k}") for k in ("sdp", "cp", "dp", "edm"))
    c = sdp.config
    assert c.down_dims == (32, 64, 128) and c.full_res_skip and c.prediction_type == "sample"
    assert sdp.provenance["iterations"] == 12000 and c.num_chunks == 2
    # DP-EDM: DP's windows at the same budget, on the wider UNet 64-128-256 that fits EDM's
    # target (EDM's preconditioning fixes the target: prediction_type unused)
    assert edm.config == dp.config.replace(kind="edm", prediction_type="epsilon", down_dims=(64, 128, 256))
    assert edm.provenance["iterations"] == 12000
    # Consistency Policy: distilled from the shipped DP-EDM, as the papers' CPs are (its network,
    # windows and normalisers; an EDM-parametrised student)
    assert cp.config == edm.config.replace(kind="cp", cp_teacher="edm") and cp.provenance["iterations"] == 4000
    teacher = build_model(edm.config)
    teacher.load_state_dict(edm.weights)
    # the teacher as trained (Door's CP was distilled before its teacher was copied into checkpoints/)
    t = cp.provenance["teacher"]
    assert Path(t["checkpoint"]).name == f"{task}-edm" and t["iterations"] == 12000
    assert t["weights_sha256"] == weights_digest(teacher)
    for a, b in ((cp.obs_normalizer, edm.obs_normalizer), (cp.action_normalizer, edm.action_normalizer)):
        assert torch.equal(a.scale, b.scale) and torch.equal(a.offset, b.offset)


def test_door_sdp_recipe_is_the_lanes_and_the_relocate_sdps():
    """``LANE=door-baselines`` trains the Door SDP with the recipe of the Relocate one (the
    lane's COMMON flags, 12000 iterations), and its windows are the Door DP's; the lane is
    Relocate's for DP-EDM and CP too."""
    sdp, rsdp, dp = (load_checkpoint(ROOT / "checkpoints" / n) for n in ("door-sdp", "relocate-sdp", "door-dp"))
    c = sdp.config
    assert c.kind == "sdp" and c.env_id == "AdroitHandDoor-v1" and c.num_chunks == rsdp.config.num_chunks == 2
    for k in ("down_dims", "full_res_skip", "prediction_type", "obs_horizon", "pred_horizon", "action_horizon"):
        assert getattr(c, k) == getattr(rsdp.config, k) == getattr(dp.config, k), k
    assert sdp.provenance["iterations"] == 12000
    # the options both record (the newer trainer records more: the CP ones, unused by SDP)
    a, b = sdp.provenance["train_config"], rsdp.provenance["train_config"]
    assert {k: a[k] for k in b} == b
    assert sdp.provenance["data_file"] == dp.provenance["data_file"] and sdp.obs_normalizer.min_range == pytest.approx(0.02)
    script = (ROOT / "scripts" / "train-shipped.sh").read_text()
    lanes = {k: [ln.strip() for ln in script.split(f'if [ "$LANE" = {k}-baselines ]')[1].split("fi\n")[0].splitlines()
                 if "train " in ln] for k in ("door", "relocate")}
    # Door's lane is Relocate's, word for word but for the task
    assert lanes["door"] == [ln.replace("relocate", "door").replace("RELOCATE", "DOOR").replace("Relocate", "Door")
                             for ln in lanes["relocate"]] and len(lanes["door"]) == 3


def test_relocate_baselines_short_episode_through_the_server(tmp_path):
    envvars = {**os.environ, "OMP_NUM_THREADS": "1"}
    args = ["--ckpt", str(ROOT / "checkpoints" / "relocate-sdp"), "--ckpt", f"{ROOT / 'checkpoints' / 'relocate-cp'}:cm8",
            "--ckpt", f"{ROOT / 'checkpoints' / 'relocate-edm'}:heun8", "--dp-samplers", "ddim8", "--http", "127.0.0.1:0"]
    with ServerProcess(args, env=envvars) as srv:
        for model in ("relocate-sdp-ddim8", "relocate-cp-cm8", "relocate-edm-heun8"):
            out = tmp_path / model
            r = subprocess.run(
                [str(BIN / "rnrdp-client"), "--env", "Relocate", "--server", srv.http, "--model", model,
                 "--episodes", "1", "--max-steps", "12", "--out", str(out), "--no-progress", "--no-plots"],
                capture_output=True, text=True, timeout=300, env=envvars,
            )
            assert r.returncode == 0, r.stderr[-3000:]
            rep = json.loads((out / "report.json").read_text())
            assert rep["model"]["name"] == model and rep["model"]["kind"] == model.split("-")[1]
            assert rep["latency_ms"]["n"] == 12


VISUAL = ("door-rgb-rnrdp", "door-rgb-dp")
VISUAL_ITERS = 8000  # scripts/train-shipped.sh's VISUAL_ITERS, one budget for the pair


@pytest.mark.parametrize("name", VISUAL)
def test_visual_pair_recipe_and_cameras_are_recorded(name):
    """The visual pair: the Door camera at 84x84 with the hand's 27 joint positions, the
    small-CNN encoder (ResNet-18 would not fit 25 MB), the Adroit recipe at the budgets
    scripts/train-shipped.sh names."""
    ck = load_checkpoint(ROOT / "checkpoints" / name)
    c, prov = ck.config, ck.provenance
    assert c.image_keys == ("vil_camera_rgb",) and c.image_shapes == ((84, 84, 3),)
    assert c.image_encoder == "small" and c.image_crop is None  # whole frames: the fixed camera's door moves little
    assert c.down_dims == (32, 64, 128) and c.full_res_skip and c.prediction_type == "sample"
    # both at 8000: RNR-DP 73% (45% at 4000), DP-DDIM-8 88% (53%; docs/results/2026-12-25-camera-door-8k.md)
    assert prov["train_config"]["batch_size"] == 64 and prov["iterations"] == VISUAL_ITERS
    assert f"VISUAL_ITERS=${{VISUAL_ITERS:-{VISUAL_ITERS}}}" in (ROOT / "scripts" / "train-shipped.sh").read_text()
    if c.kind == "rnrdp":
        assert c.buffer_size == 24 and prov["train_config"]["loss_weight"] == "min-snr"
        # trained on the laddering's patterns too: 25% with --init ladder-matched, 14% with
        # ladder, against 8% without (docs/results/2026-12-22-laddering.md); and with the
        # state window blanked on 30% of samples, so it reads its camera (camera use 0.09 ->
        # 1.29): 45% with --init ladder-matched (docs/results/2026-12-24-camera-door.md)
        assert prov["train_config"]["p_ladder"] == 0.3 and prov["train_config"]["state_dropout"] == 0.3
        assert not prov["camera_use"]["ignores_camera"] and prov["camera_use"]["ratio"] > 1


def test_visual_pair_short_episode_through_the_server(tmp_path):
    envvars = {**os.environ, "OMP_NUM_THREADS": "1"}
    # unnamed: a visual checkpoint's default name carries its obs mode (door-rgb-<kind>)
    args = ["--ckpt", str(ROOT / "checkpoints" / "door-rgb-rnrdp"),
            "--ckpt", f"{ROOT / 'checkpoints' / 'door-rgb-dp'}:ddim8", "--http", "127.0.0.1:0"]
    with ServerProcess(args, env=envvars) as srv:
        for model in ("door-rgb-rnrdp", "door-rgb-dp-ddim8"):
            out = tmp_path / model
            r = subprocess.run(
                [str(BIN / "rnrdp-client"), "--env", "Door", "--obs", "rgb", "--server", srv.http, "--model", model,
                 "--episodes", "1", "--max-steps", "12", "--out", str(out), "--no-progress", "--no-plots"],
                capture_output=True, text=True, timeout=300, env=envvars,
            )
            assert r.returncode == 0, r.stderr[-3000:]
            rep = json.loads((out / "report.json").read_text())
            assert rep["model"]["name"] == model and rep["latency_ms"]["n"] == 12
