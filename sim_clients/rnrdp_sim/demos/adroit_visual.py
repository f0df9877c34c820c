"""Adroit demos with camera frames, in the Minari layout (``rnrdp-demos adroit --obs rgb|rgbd``).

The same scripted expert and seeds as the state demos run, a :class:`MujocoCamera` renders
every observation, and each successful episode is appended to the dataset as soon as it
ends (a few hundred episodes of frames never sit in memory together)::

    <out>/rnrdp/<task>/<expert>-<obs>-<size>-v0/data/main_data.hdf5
        episode_<k>/observations/state            (T+1, C_s)     float32  robot joints only
        episode_<k>/observations/<cam>_rgb        (T+1, H, W, 3) uint8    one frame per chunk
        episode_<k>/observations/<cam>_depth      (T+1, H, W, 1) uint16 mm  (rgbd)
        episode_<k>/actions, rewards, terminations, truncations, infos/success, infos/state/*
        root attrs: state_dims (JSON list of the state obs indices kept), state_source, camera
    .../data/metadata.json   Minari's own (dict observation space, env spec, jpeg_encoding false)

Minari's writer makes the metadata and the empty file; the episodes are written here with
h5py because Minari picks its own chunk shape, and training reads frames one at a time.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path
from typing import Optional

import numpy as np

COMPRESSIONS = ("none", "gzip", "lzf")


def visual_dataset_id(task: str, expert: str, obs_mode: str, size: int) -> str:
    """``rnrdp/<task>/<expert>-<obs>-<size>-v0``, beside the state demos' id."""
    return f"rnrdp/{task.lower()}/{expert}-{obs_mode}-{size}-v0"


def observation_space(state_dim: int, frames: dict[str, tuple[tuple[int, ...], np.dtype]]):
    """The gymnasium Dict space the dataset's observations come from."""
    from gymnasium import spaces

    sub = {"state": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)}
    for key, (shape, dtype) in frames.items():
        sub[key] = spaces.Box(0, np.iinfo(dtype).max, shape, dtype)
    return spaces.Dict(sub)


class VisualWriter:
    """Creates the dataset, then :meth:`add` appends one recorded episode at a time."""

    def __init__(self, *, dataset_id: str, out: Optional[str], env, camera, state_dims,
                 compression: str = "none", overwrite: bool = False, algorithm_name: str = "",
                 description: str = ""):
        import minari
        from minari.storage import get_dataset_path

        from .adroit import _datasets_path

        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        self.camera, self.state_dims = camera, tuple(int(i) for i in state_dims)
        self.compression = None if compression == "none" else compression
        size = camera.size
        frames = {k: ((size, size, 3 if k.endswith("_rgb") else 1), np.dtype(np.uint8 if k.endswith("_rgb") else np.uint16))
                  for k in camera.keys}
        with _datasets_path(out):
            self.path = Path(get_dataset_path(dataset_id))
            if self.path.exists():
                if not overwrite:
                    raise FileExistsError(f"{self.path} exists (pass --overwrite to replace it)")
                shutil.rmtree(self.path)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*author_email.*")
                minari.create_dataset_from_buffers(
                    dataset_id=dataset_id, buffer=[], env=env, eval_env=env.spec,
                    observation_space=observation_space(len(self.state_dims), frames),
                    algorithm_name=algorithm_name, author="rnrdp",
                    code_permalink="rnrdp: sim_clients/rnrdp_sim/demos/adroit_visual.py (rnrdp_sim.demos.adroit_visual)",
                    description=description, requirements=["gymnasium-robotics>=1.4", "mujoco>=3.1"],
                    jpeg_encoding=False,
                )
        self.h5_path = self.path / "data" / "main_data.hdf5"
        self.episodes = self.steps = 0
        import h5py

        # Open for the whole run: a reader opening the file mid-run then fails at once,
        # instead of holding a lock the next append would trip over.
        self._file = h5py.File(self.h5_path, "a", track_order=True)
        f = self._file
        f.attrs["state_dims"] = json.dumps(list(self.state_dims))
        f.attrs["state_source"] = f"indices into the {env.spec.id} state observation: the robot's joint positions"
        f.attrs["camera"] = camera.camera
        f.flush()

    def add(self, ep) -> None:
        """Append one successful episode (``adroit.Episode`` with ``frames`` recorded)."""
        obs = np.stack(ep.observations)[:, list(self.state_dims)].astype(np.float32)
        f = self._file
        g = f.create_group(f"episode_{self.episodes}")
        g.attrs.update(id=self.episodes, seed=int(ep.seed), total_steps=len(ep.actions))
        o = g.create_group("observations")
        o.create_dataset("state", data=obs)
        for key in self.camera.keys:
            data = np.stack([fr[key] for fr in ep.frames])
            o.create_dataset(key, data=data, chunks=(1, *data.shape[1:]), compression=self.compression)
        g.create_dataset("actions", data=np.stack(ep.actions).astype(np.float32))
        g.create_dataset("rewards", data=np.asarray(ep.rewards, np.float64))
        g.create_dataset("terminations", data=np.asarray(ep.terminations, bool))
        g.create_dataset("truncations", data=np.asarray(ep.truncations, bool))
        infos = g.create_group("infos")
        infos.create_dataset("success", data=np.asarray(ep.successes, bool))
        for k in ep.states[0]:
            infos.create_dataset(f"state/{k}", data=np.stack([s[k] for s in ep.states]))
        f.flush()
        self.episodes += 1
        self.steps += len(ep.actions)
        self._update_metadata()

    def close(self) -> None:
        self._file.close()

    def _update_metadata(self) -> None:
        from minari.dataset.minari_storage import MinariStorage

        storage = MinariStorage.read(self.path / "data")
        storage.update_metadata({"total_episodes": self.episodes, "total_steps": self.steps,
                                 "dataset_size": storage.get_size()})


def run_visual(args, n: int, max_attempts: int, perturb: float) -> int:
    """``rnrdp-demos adroit --obs rgb|rgbd``: collect and write as episodes succeed."""
    import sys

    from rnrdp_sim.cameras import PROPRIO_DIMS, MujocoCamera

    from .adroit import TASKS, collect, make_task_env

    if args.eval_only or getattr(args, "check", False):
        raise SystemExit("--obs rgb|rgbd writes visual demos; --eval-only and --check work on --obs state")
    task, cfg = args.env, TASKS[args.env]
    env = make_task_env(task)
    try:
        camera = MujocoCamera(env.unwrapped.model, args.camera, args.size, args.obs)
    except ValueError as exc:
        raise SystemExit(f"rnrdp-demos adroit: {exc}") from None
    dataset_id = args.dataset_id or visual_dataset_id(task, args.expert, args.obs, args.size)
    writer = VisualWriter(
        dataset_id=dataset_id, out=args.out, env=env, camera=camera,
        state_dims=PROPRIO_DIMS[cfg["env_id"]], compression=args.compression, overwrite=args.overwrite,
        algorithm_name=f"rnrdp scripted expert {cfg['experts'][args.expert]} ({args.expert}; successful "
                       f"episodes only), frames from camera {args.camera}",
        description=(f"Scripted expert demonstrations for {cfg['env_id']} with {args.obs} frames "
                     f"{args.size}x{args.size} from camera {args.camera}; observations/state holds only the "
                     "robot's joint positions (state_dims attribute of main_data.hdf5)."),
    )
    try:
        kept, st = collect(task, n, int(args.seed), int(max_attempts), progress=not args.no_progress,
                           perturb=perturb, expert=args.expert, camera_factory=lambda _env: camera,
                           on_success=writer.add, env=env)
    finally:
        writer.close()
    rate = st["successes"] / max(st["attempts"], 1)
    print(f"{cfg['env_id']} ({args.expert} expert, {args.obs} {args.size}x{args.size} {args.camera}): success rate "
          f"{rate:.1%} ({st['successes']}/{st['attempts']} attempts, seeds {args.seed}.."
          f"{int(args.seed) + st['attempts'] - 1}), {st['sec_per_episode']:.2f} s per episode")
    print(f"wrote {writer.episodes} successful episodes to {writer.path} (dataset id {dataset_id})")
    if writer.episodes < n:
        print(f"only {writer.episodes} of {n} requested episodes succeeded within {max_attempts} attempts",
              file=sys.stderr)
        return 2 if writer.episodes else 1
    return 0
