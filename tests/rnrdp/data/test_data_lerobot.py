"""LeRobot datasets as ``rnrdp-train --data``: a v3.0 dataset written by LeRobot's own
``LeRobotDataset.create / add_frame / save_episode`` (``lerobot_v30_tiny/``, see its MAKE.md),
a v2.1 layout, training on both kinds of policy, and one-line errors for bad data."""

from __future__ import annotations

import json
import shutil
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from rnrdp.checkpoint import load_checkpoint
from rnrdp.data import DatasetError, detect_format, find_dataset, load_demos
from rnrdp.data import lerobot
from rnrdp.train import cli

FIXTURE = Path(__file__).parent / "lerobot_v30_tiny"
LENGTHS, H, W = (5, 7, 6), 32, 48
VIDEO = "videos/observation.images.front/chunk-000/file-000.mp4"
DATA = "data/chunk-000/file-000.parquet"
TINY = ["--down-dims", "16,32,64", "--step-embed-dim", "16", "-f", "4", "--precision", "fp32", "--diag-windows", "0",
        "--batch-size", "4", "--device", "cpu", "--no-progress", "--iters", "2", "--warmup-steps", "1"]


def state(e: int, t: int) -> list[float]:
    return [e, t, e * 0.5, -t]


def action(e: int, t: int) -> list[float]:
    return [t * 0.25, e - t]


def frame(e: int, t: int) -> np.ndarray:
    """The image MAKE.md's script recorded for step ``t`` of episode ``e``."""
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, W, dtype=np.float32)[None, :].astype(np.uint8)
    img[..., 1] = 40 * e + 20 * t % 200
    img[..., 2] = 128
    return img


def assert_frames_close(got: np.ndarray, e: int) -> None:
    want = np.stack([frame(e, t) for t in range(len(got))]).astype(np.int32)
    err = np.abs(got.astype(np.int32) - want)
    # lossy AV1 / H.264 at 4:2:0: colour edges smear by a few levels, and each frame's green is within
    # 3 levels of its own on average, where a neighbouring frame's is 20 away
    green = err[..., 1].mean(axis=(1, 2))
    assert err.mean() < 3 and green.max() < 3, (err.mean(), green)


def test_reads_the_dataset_lerobot_wrote_states_actions_frames_and_stats():
    assert detect_format(FIXTURE) == "lerobot" and find_dataset(FIXTURE) == (FIXTURE, None)
    demos = load_demos(FIXTURE)
    assert [len(e) for e in demos.episodes] == list(LENGTHS)
    assert (demos.obs_dim, demos.act_dim, demos.env_id, demos.control_mode) == (4, 2, None, None)
    for e, ep in enumerate(demos.episodes):
        assert ep.obs.dtype == np.float32 and len(ep.obs) == len(ep.actions)  # one observation per action
        np.testing.assert_array_equal(ep.obs, np.array([state(e, t) for t in range(LENGTHS[e])], np.float32))
        np.testing.assert_array_equal(ep.actions, np.array([action(e, t) for t in range(LENGTHS[e])], np.float32))
        assert_frames_close(ep.images["front_rgb"].read(np.arange(LENGTHS[e])), e)
    assert demos.image_keys == {"front_rgb": ((H, W, 3), "uint8")}
    stats = json.loads((FIXTURE / "meta/stats.json").read_text())
    prov = demos.provenance
    assert prov["lerobot_stats"] == {k: stats[k] for k in ("observation.state", "action")}
    assert (prov["lerobot_codebase_version"], prov["lerobot_fps"]) == ("v3.0", 10.0)
    assert prov["lerobot_features"]["front_rgb"] == "observation.images.front"
    assert len(load_demos(FIXTURE, max_episodes=2)) == 2


def test_frames_are_decoded_per_episode_on_first_read_from_its_offset():
    ep = load_demos(FIXTURE).episodes[2]  # the last episode of the shared mp4: starts at 1.2 s
    frames = ep.images["front_rgb"]
    assert isinstance(frames, lerobot.VideoFrames) and frames.start == pytest.approx(1.2)
    key = (frames.path, frames.start, frames.shape)
    lerobot._CACHE.items.pop(key, None)
    idx = np.array([5, 0, 5, 3])
    got = frames.read(idx)
    assert key in lerobot._CACHE.items  # the whole episode, once
    np.testing.assert_array_equal(got, frames.read(np.arange(6))[idx])
    with pytest.raises(IndexError, match="out of range"):
        frames.read(np.array([6]))


def write_v21(root: Path, demos) -> None:
    """The demos in LeRobot's v2.1 layout: a parquet and an mp4 per episode, episodes.jsonl."""
    info = json.loads((FIXTURE / "meta/info.json").read_text())
    info.update(codebase_version="v2.1", total_chunks=1,
                data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    (root / "meta").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    lines = []
    for e, ep in enumerate(demos.episodes):
        T = len(ep)
        path = root / f"data/chunk-000/episode_{e:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({
            "observation.state": pa.array(ep.obs.tolist(), pa.list_(pa.float32())),  # variable-size lists
            "action": pa.array(ep.actions.tolist(), pa.list_(pa.float32())),
            # rows stored last frame first: the reader orders them by frame_index
            "frame_index": np.arange(T), "episode_index": np.full(T, e)}).take(np.arange(T)[::-1]), path)
        video = root / f"videos/chunk-000/observation.images.front/episode_{e:06d}.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        with av.open(str(video), "w") as c:
            s = c.add_stream("libx264", rate=10, options={"crf": "12"})
            s.height, s.width, s.pix_fmt = H, W, "yuv420p"
            for t in range(T):
                f = av.VideoFrame.from_ndarray(frame(e, t), format="rgb24")
                f.pts, f.time_base = t, Fraction(1, 10)
                c.mux(s.encode(f))
            c.mux(s.encode())
        lines.append(json.dumps({"episode_index": e, "tasks": ["toy"], "length": T}))
    (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")


def test_reads_the_v21_layout(tmp_path):
    src = load_demos(FIXTURE)
    write_v21(tmp_path / "v21", src)
    demos = load_demos(tmp_path / "v21")
    assert [len(e) for e in demos.episodes] == list(LENGTHS) and demos.provenance["lerobot_codebase_version"] == "v2.1"
    for e, (a, b) in enumerate(zip(src.episodes, demos.episodes)):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
        assert_frames_close(b.images["front_rgb"].read(np.arange(len(b))), e)


@pytest.mark.parametrize("image_keys", ["all", "none"])
def test_rnrdp_train_trains_on_it(tmp_path, capsys, image_keys):
    out = tmp_path / "c.pt"
    argv = ["--data", str(FIXTURE), "--task", "toy", "--env-id", "Toy-v0", "--out", str(out),
            "--image-keys", image_keys, *TINY]
    assert cli.main(argv) == 0, capsys.readouterr().err
    ck = load_checkpoint(out)
    assert ck.config.image_keys == (("front_rgb",) if image_keys == "all" else ())
    assert ck.provenance["iterations"] == 2 and ck.provenance["data_file"] == str(FIXTURE)


def _edit_info(root: Path, edit) -> None:
    info = json.loads((root / "meta/info.json").read_text())
    edit(info)
    (root / "meta/info.json").write_text(json.dumps(info))


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


BAD = {
    "no info.json": (lambda r: (r / "meta/info.json").unlink(), "meta/info.json: missing"),
    "feature missing": (lambda r: _edit_info(r, lambda i: i["features"].pop("action")),
                        "meta/info.json: feature 'action' is missing"),
    "state not 1-D": (lambda r: _edit_info(r, lambda i: i["features"]["observation.state"].update(shape=[2, 2])),
                      "meta/info.json: feature 'observation.state' has shape [2, 2]; rnrdp reads a 1-D vector"),
    "data wider than declared": (lambda r: _edit_info(r, lambda i: i["features"]["action"].update(shape=[3])),
                                 f"{DATA}: column 'action' rows hold [2] values; info.json says shape [3]"),
    "grey camera": (lambda r: _edit_info(r, lambda i: i["features"]["observation.images.front"].update(shape=[H, W, 1])),
                    "meta/info.json: feature 'observation.images.front' has 1 channels"),
    "camera size": (lambda r: _edit_info(r, lambda i: i["features"]["observation.images.front"].update(shape=[30, W, 3])),
                    f"{VIDEO}: feature 'observation.images.front' of episode 2: frames are 32x48, info.json says 30x48"),
    "version": (lambda r: _edit_info(r, lambda i: i.update(codebase_version="v1.6")),
                "meta/info.json: field 'codebase_version' is 'v1.6'; rnrdp reads v3.0, v2.1, v2.0"),
    "truncated parquet": (lambda r: _truncate(r / DATA), f"{DATA}: not a readable parquet file (truncated or damaged)"),
    # the file's last episode is checked at load time: its frames are the ones a cut file lacks
    "truncated video": (lambda r: _truncate(r / VIDEO), f"{VIDEO}: feature 'observation.images.front' of episode 2: "
                        "not a decodable video (truncated or damaged): no frame at 1.700s"),
    "not a video": (lambda r: (r / VIDEO).write_bytes(b"\x00" * 64), f"{VIDEO}: feature 'observation.images.front' of "
                    "episode 2: not a decodable video"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_data_is_one_line_naming_the_file_and_field(tmp_path, capsys, case):
    root = tmp_path / "ds"
    shutil.copytree(FIXTURE, root)
    spoil, want = BAD[case]
    spoil(root)
    argv = ["--data", str(root), "--task", "toy", "--env-id", "Toy-v0", "--out", str(tmp_path / "c.pt"), *TINY]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-train: error: ") and "\n" not in err, err
    assert f"{root}/{want}" in err, err
    with pytest.raises(DatasetError):
        load_demos(root)
