"""``rnrdp-demos export-lerobot``: the project's demos (a ManiSkill .h5, a visual Minari
dataset) written as a LeRobot v3.0 dataset load back equal (states and actions exactly,
frames within H.264's loss), train, keep their task, and bad requests fail in one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from rnrdp.data import DatasetError, check_task, load_demos
from rnrdp_sim.demos import cli

ENV_ID, MODE = "StackCube-v1", "pd_ee_delta_pos"
LENGTHS, H, W = (6, 9, 5), 24, 32


def write_maniskill(root: Path) -> Path:
    """A state-only ManiSkill trajectory pair (``.h5`` + ``.json``), RecordEpisode's layout."""
    rng = np.random.default_rng(0)
    h5_path = root / "trajectory.state.pd_ee_delta_pos.h5"
    with h5py.File(h5_path, "w") as h5:
        for i, T in enumerate(LENGTHS):
            h5[f"traj_{i}/obs"] = rng.normal(size=(T + 1, 7)).astype(np.float32)
            h5[f"traj_{i}/actions"] = rng.uniform(-1, 1, size=(T, 4)).astype(np.float32)
    h5_path.with_suffix(".json").write_text(json.dumps({
        "env_info": {"env_id": ENV_ID, "env_kwargs": {"obs_mode": "state", "control_mode": MODE}},
        "episodes": [{"episode_id": i, "control_mode": MODE, "elapsed_steps": T} for i, T in enumerate(LENGTHS)]}))
    return h5_path


def frames(e: int, n: int, channels: int = 3, dtype=np.uint8) -> np.ndarray:
    """Smooth frames whose green level steps 12 per row: a decoded frame is checkable."""
    x = np.zeros((n, H, W, channels), dtype)
    x[..., 0] = np.linspace(0, 255, W)[None, None, :]
    if channels == 3:
        x[..., 1] = (30 * e + 12 * np.arange(n))[:, None, None] % 240
        x[..., 2] = 100
    return x


def write_minari_visual(root: Path) -> Path:
    """A Minari dataset with ``state`` + ``front_rgb`` + ``wrist_depth`` observations."""
    rng = np.random.default_rng(1)
    ds = root / "rnrdp" / "toy" / "vis-v0"
    (ds / "data").mkdir(parents=True)
    with h5py.File(ds / "data" / "main_data.hdf5", "w") as h5:
        for i, T in enumerate(LENGTHS):
            g = h5.create_group(f"episode_{i}")
            g["observations/state"] = rng.normal(size=(T + 1, 3)).astype(np.float32)
            g["observations/front_rgb"] = frames(i, T + 1)
            g["observations/wrist_depth"] = frames(i, T + 1, 1, np.uint16)
            g["actions"] = rng.uniform(-1, 1, size=(T, 2)).astype(np.float32)
    (ds / "data" / "metadata.json").write_text(json.dumps({"env_spec": json.dumps({"id": "Toy-v0"})}))
    return ds


def export(capsys, data: Path, out: Path, *extra: str) -> tuple[int, str, str]:
    code = cli.main(["export-lerobot", "--data", str(data), "--out", str(out), *extra])
    got = capsys.readouterr()
    return code, got.out, got.err


def assert_same_steps(src, back) -> None:
    assert [len(e) for e in back.episodes] == [len(e) for e in src.episodes]
    for a, b in zip(src.episodes, back.episodes):
        T = len(a)
        # the observation after the last action has no frame in LeRobot's layout (training never reads it)
        np.testing.assert_array_equal(b.obs, a.obs[:T])
        np.testing.assert_array_equal(b.actions, a.actions)


def test_a_maniskill_h5_round_trips_exactly_and_keeps_its_task(tmp_path, capsys):
    h5_path = write_maniskill(tmp_path)
    out = tmp_path / "lerobot"
    code, stdout, err = export(capsys, h5_path, out, "--fps", "20")
    assert code == 0, err
    assert json.loads(stdout) == {"out": str(out), "episodes": 3, "frames": sum(LENGTHS), "cameras": [], "codec": None}
    src, back = load_demos(h5_path), load_demos(out)
    assert_same_steps(src, back)
    assert (back.env_id, back.control_mode) == (ENV_ID, MODE)
    check_task(back, ENV_ID, MODE)
    with pytest.raises(DatasetError, match="do not match the task"):
        check_task(back, "PickCube-v1", MODE)
    info = json.loads((out / "meta/info.json").read_text())
    assert (info["codebase_version"], info["fps"], info["total_episodes"], info["total_frames"]) == ("v3.0", 20, 3, 20)
    assert info["features"]["observation.state"]["shape"] == [7] and info["video_path"] is None
    stats = json.loads((out / "meta/stats.json").read_text())
    acts = np.concatenate([e.actions for e in src.episodes])
    np.testing.assert_allclose(stats["action"]["mean"], acts.mean(0), rtol=1e-6)
    assert stats["action"]["count"] == [20]
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["episode_index"], e["length"], e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [
        (0, 6, 0, 6), (1, 9, 6, 15), (2, 5, 15, 20)]
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pydict()
    assert tasks == {"task_index": [0], "task": [f"{ENV_ID} demonstrations"]}
    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    assert data["index"] == list(range(20)) and data["timestamp"][6:8] == pytest.approx([0.0, 0.05])


@pytest.mark.parametrize("per_episode", [False, True])
def test_camera_demos_round_trip_through_h264_and_train(tmp_path, capsys, per_episode):
    ds = write_minari_visual(tmp_path)
    out = tmp_path / "lerobot"
    extra = ["--data-file-mb", "0", "--video-file-mb", "0"] if per_episode else []
    code, stdout, err = export(capsys, ds, out, *extra)
    assert code == 0, err
    assert "wrist_depth: depth stream left out" in err and json.loads(stdout)["codec"] == "h264 (libx264)"
    videos = sorted(p.relative_to(out).as_posix() for p in (out / "videos").rglob("*.mp4"))
    files = 3 if per_episode else 1
    assert videos == [f"videos/observation.images.front/chunk-000/file-{i:03d}.mp4" for i in range(files)]
    assert len(list((out / "data").rglob("*.parquet"))) == files
    src, back = load_demos(ds), load_demos(out)
    assert_same_steps(src, back)
    assert back.image_keys == {"front_rgb": ((H, W, 3), "uint8")} and back.env_id == "Toy-v0"
    for e, ep in enumerate(back.episodes):
        got = ep.images["front_rgb"].read(np.arange(len(ep))).astype(np.int32)
        want = frames(e, len(ep)).astype(np.int32)
        # crf 18, 4:2:0: a few levels off on average (measured 2.2); each frame's green within 3 levels of
        # its own on average, where a neighbouring frame would be 12 away
        err = np.abs(got - want)
        green = err[..., 1].mean(axis=(1, 2))
        assert err.mean() < 3 and green.max() < 3, (err.mean(), green)
    if per_episode:
        return
    from rnrdp.checkpoint import load_checkpoint
    from rnrdp.train import cli as train_cli

    ckpt = tmp_path / "c.pt"
    argv = ["--data", str(out), "--task", "toy", "--env-id", "Toy-v0", "--out", str(ckpt), "--iters", "2",
            "--warmup-steps", "1", "--down-dims", "16,32,64", "--step-embed-dim", "16", "-f", "4", "--precision",
            "fp32", "--diag-windows", "0", "--batch-size", "4", "--device", "cpu", "--no-progress"]
    assert train_cli.main(argv) == 0, capsys.readouterr().err
    ck = load_checkpoint(ckpt)
    assert ck.config.image_keys == ("front_rgb",) and ck.provenance["iterations"] == 2


def test_the_export_does_not_import_torch(tmp_path):
    h5_path = write_maniskill(tmp_path)
    code = (
        "import sys\n"
        "from rnrdp_sim.demos import cli\n"
        f"assert cli.main(['export-lerobot', '--data', {str(h5_path)!r}, '--out', {str(tmp_path / 'o')!r}]) == 0\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_bad_requests_fail_in_one_line(tmp_path, capsys):
    h5_path = write_maniskill(tmp_path)
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "x").write_text("")
    odd = tmp_path / "odd"
    with h5py.File(odd.with_suffix(".hdf5"), "w") as h5:
        pass
    cases = [
        ((h5_path, taken), f"--out {taken}: exists and is not an empty folder"),
        ((tmp_path / "nothing.h5", tmp_path / "o1"), f"{tmp_path / 'nothing.h5'}: no such file or directory"),
        ((odd.with_suffix(".hdf5"), tmp_path / "o2"), "key 'traj_0' / 'episode_0' / 'observations' is missing"),
        ((h5_path, tmp_path / "o3", "--crf", "60"), "--crf must be in 0..51, got 60"),
    ]
    for (data, out, *extra), want in cases:
        code, _, err = export(capsys, data, out, *extra)
        assert code == 2 and err.count("\n") == 1 and err.startswith("rnrdp-demos export-lerobot: error: "), err
        assert want in err, err
    # frames of odd size need the full-resolution colour format
    ds = write_minari_visual(tmp_path / "v")
    with h5py.File(ds / "data" / "main_data.hdf5", "a") as h5:
        for i, T in enumerate(LENGTHS):
            del h5[f"episode_{i}/observations/front_rgb"]
            h5[f"episode_{i}/observations/front_rgb"] = frames(i, T + 1)[:, :-1]
    code, _, err = export(capsys, ds, tmp_path / "o4")
    assert code == 2 and f"camera 'front_rgb' frames are {H - 1}x{W}: --pix-fmt yuv420p needs even sizes" in err, err
    code, _, err = export(capsys, ds, tmp_path / "o5", "--pix-fmt", "yuv444p")
    assert code == 0, err
    assert load_demos(tmp_path / "o5").image_keys["front_rgb"] == ((H - 1, W, 3), "uint8")
