"""Scripted Adroit experts and Minari dataset writing (``rnrdp-demos adroit``).

The D4RL human demonstrations cannot be downloaded here, so the project makes
its own: a scripted feedback expert (IK + gravity-compensated joint targets,
see ``adroit_relocate`` and ``adroit_door``) runs seed after seed, and only
the successful episodes are written, with Minari's own writer
(``minari.create_dataset_from_buffers``), in the layout of
``D4RL/relocate/human-v2``::

    <out>/<namespace>/<task>/<name>-v<k>/data/main_data.hdf5
        episode_<k>/observations   (T+1, obs_dim)  float64
        episode_<k>/actions        (T, act_dim)    float32
        episode_<k>/rewards        (T,)
        episode_<k>/terminations   (T,)
        episode_<k>/truncations    (T,)
        episode_<k>/infos/success  (T+1,)   (the reset entry is False)
        episode_<k>/infos/state/*  (T+1, .) env.get_env_state() at every step
        episode attrs: id, seed, total_steps
    <out>/<namespace>/<task>/<name>-v<k>/data/metadata.json   (env_spec etc.)

With ``MINARI_DATASETS_PATH=<out>``, ``minari.load_dataset(dataset_id)``
loads it and ``dataset.recover_environment()`` rebuilds the env (the env
spec, with its id and ``max_episode_steps``, is in the metadata).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import inspect
import os
import shutil
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

TASKS = {
    "Relocate": dict(
        env_id="AdroitHandRelocate-v1",
        max_steps=400,
        experts={
            "observed": "rnrdp_sim.demos.adroit_relocate:RelocateObsExpert",
            "timed": "rnrdp_sim.demos.adroit_relocate:RelocateTimedExpert",
            "multimodal": "rnrdp_sim.demos.adroit_relocate:RelocateMultimodalExpert",
        },
    ),
    "Door": dict(
        env_id="AdroitHandDoor-v1",
        max_steps=300,
        experts={
            "observed": "rnrdp_sim.demos.adroit_door:DoorObsExpert",
            "timed": "rnrdp_sim.demos.adroit_door:DoorTimedExpert",
            "multimodal": "rnrdp_sim.demos.adroit_door:DoorMultimodalExpert",
        },
    ),
    "Hammer": dict(
        env_id="AdroitHandHammer-v1",
        max_steps=400,
        experts={
            "observed": "rnrdp_sim.demos.adroit_hammer:HammerObsExpert",
            "multimodal": "rnrdp_sim.demos.adroit_hammer:HammerMultimodalExpert",
        },
    ),
    "Pen": dict(
        env_id="AdroitHandPen-v1",
        max_steps=200,
        experts={"planner": "rnrdp_sim.demos.adroit_pen:PenPlannerExpert"},
        default_expert="planner",
    ),
}
# ``observed``: actions are a pure function of the current observation (learnable);
# ``timed``: the first experts, phases on step counters and hidden command integrators
# (kept as the hard-to-clone baseline of the learnability check); ``planner`` (Pen, where
# no scripted controller keeps a steep pen in the hand): MPPI on the simulator's state.
EXPERTS = ("observed", "timed", "multimodal", "planner")
DEFAULT_EXPERT = "observed"
for _name, _cfg in TASKS.items():
    _cfg.setdefault("default_expert", DEFAULT_EXPERT)
    _cfg["expert"] = _cfg["experts"][_cfg["default_expert"]]


def default_expert(task: str) -> str:
    """The expert a task's demos come from unless ``--expert`` names another."""
    return TASKS[task]["default_expert"]


def dataset_id_for(task: str, expert: Optional[str] = None) -> str:
    """``rnrdp/<task>/<expert>-v0``: two experts' demos never share a dataset id."""
    return f"rnrdp/{task.lower()}/{expert or default_expert(task)}-v0"


def expert_factory_for(cls) -> Callable:
    """``(env, seed) -> expert``: an expert that draws (multimodal, planner) draws from the
    episode's seed."""
    if "seed" in inspect.signature(cls).parameters:
        return lambda env, s: cls(env, seed=s)
    return lambda env, s: cls(env)


def _load_expert_class(spec: str):
    import importlib

    mod, cls = spec.split(":")
    return getattr(importlib.import_module(mod), cls)


def make_task_env(task: str):
    from .adroit_common import make_env

    cfg = TASKS[task]
    return make_env(cfg["env_id"], cfg["max_steps"])


# ----------------------------------------------------------------------------
# One episode
# ----------------------------------------------------------------------------
@dataclass
class Episode:
    seed: int
    success: bool
    first_success: Optional[int]
    observations: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    rewards: list = field(default_factory=list)
    terminations: list = field(default_factory=list)
    truncations: list = field(default_factory=list)
    successes: list = field(default_factory=list)
    states: list = field(default_factory=list)
    frames: list = field(default_factory=list)  # camera frames by image key, one dict per observation

    def to_buffer(self):
        """Minari ``EpisodeBuffer`` (infos with the reset entry, T+1 long)."""
        from minari.data_collector.episode_buffer import EpisodeBuffer

        state = {k: np.stack([s[k] for s in self.states]) for k in self.states[0]}
        return EpisodeBuffer(
            seed=int(self.seed),
            observations=np.stack(self.observations),
            actions=np.stack(self.actions).astype(np.float32),
            rewards=np.asarray(self.rewards, dtype=np.float64),
            terminations=np.asarray(self.terminations, dtype=bool),
            truncations=np.asarray(self.truncations, dtype=bool),
            infos={"success": np.asarray(self.successes, dtype=bool), "state": state},
        )


def rollout(env, expert, seed: int, record: bool = True, perturb: float = 0.0, camera=None) -> Episode:
    """Run ``expert`` for one full episode from ``env.reset(seed=seed)``.

    ``perturb`` > 0 (DART-style): the env executes the expert's action plus Gaussian noise
    of that standard deviation (actions live in [-1, 1]; seeded by ``seed``), while the
    episode records the expert's clean action.  The expert is closed-loop, so the demos
    then show it recovering from states off its own path -- the states a learned policy
    drifts into.

    ``camera`` (a :class:`rnrdp_sim.cameras.MujocoCamera`): recorded episodes also keep its
    frames of every observation in ``frames``."""
    u = env.unwrapped
    obs, _ = env.reset(seed=int(seed))
    expert.reset(obs)
    noise = np.random.default_rng([int(seed), 0x0DA27]) if perturb > 0 else None
    ep = Episode(seed=int(seed), success=False, first_success=None)
    if record:
        ep.observations.append(obs.copy())
        ep.successes.append(False)
        ep.states.append(u.get_env_state())
        if camera is not None:
            ep.frames.append(camera.render(u.data))
    t = 0
    while True:
        a = expert.act(obs)
        executed = a
        if noise is not None:
            executed = np.clip(a + noise.normal(0.0, perturb, np.shape(a)), -1.0, 1.0).astype(np.float32)
        obs, r, term, trunc, info = env.step(executed)
        ok = bool(info.get("success", False))
        if ok and not ep.success:
            ep.success, ep.first_success = True, t
        if record:
            ep.observations.append(obs.copy())
            ep.actions.append(np.asarray(a, dtype=np.float32).copy())
            ep.rewards.append(float(r))
            ep.terminations.append(bool(term))
            ep.truncations.append(bool(trunc))
            ep.successes.append(ok)
            ep.states.append(u.get_env_state())
            if camera is not None:
                ep.frames.append(camera.render(u.data))
        t += 1
        if term or trunc:
            return ep


# ----------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------
@contextlib.contextmanager
def _datasets_path(out: Optional[str]):
    old = os.environ.get("MINARI_DATASETS_PATH")
    if out is not None:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(out).resolve())
    try:
        yield
    finally:
        if out is not None:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old


def write_dataset(episodes, env, dataset_id: str, out: Optional[str], task: str,
                  overwrite: bool = False, description: Optional[str] = None,
                  expert: Optional[str] = None) -> Path:
    """Write successful ``episodes`` as a Minari dataset; return its directory."""
    import minari
    from minari.storage import get_dataset_path

    assert all(ep.success for ep in episodes), "only successful episodes are written"
    expert = expert or default_expert(task)
    with _datasets_path(out):
        path = Path(get_dataset_path(dataset_id))
        if path.exists():
            if not overwrite:
                raise FileExistsError(f"{path} exists (pass --overwrite to replace it)")
            shutil.rmtree(path)
        cfg = TASKS[task]
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*author_email.*")
            minari.create_dataset_from_buffers(
                dataset_id=dataset_id,
                buffer=[ep.to_buffer() for ep in episodes],
                env=env,  # its spec (id, max_episode_steps) goes into the metadata
                eval_env=env.spec,
                # the expert's module:Class is named here so that tools reading the
                # dataset (rnrdp-demos check) can rebuild the expert that made it
                algorithm_name=f"rnrdp scripted expert {cfg['experts'][expert]} ({expert}; successful episodes only)",
                author="rnrdp",
                code_permalink="rnrdp: sim_clients/rnrdp_sim/demos/adroit.py (rnrdp_sim.demos.adroit)",
                description=description
                or (f"Scripted expert demonstrations for {cfg['env_id']} "
                    f"({cfg['max_steps']} steps each); only successful episodes are kept. "
                    "infos/state holds env.get_env_state() at every step (reset included)."),
                requirements=["gymnasium-robotics>=1.4", "mujoco>=3.1"],
            )
    return path


# ----------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------
def collect(task: str, n: int, seed: int, max_attempts: int, eval_only: bool = False,
            expert_factory: Optional[Callable] = None, progress: bool = True, perturb: float = 0.0,
            expert: Optional[str] = None, camera_factory: Optional[Callable] = None,
            on_success: Optional[Callable] = None, env=None, workers: int = 1):
    """Run seeds ``seed, seed+1, ...``.

    ``eval_only``: exactly ``n`` seeds, nothing recorded.  Otherwise: until
    ``n`` successes or ``max_attempts`` seeds.  Returns (kept episodes, stats).
    ``camera_factory(env)``: a camera whose frames the episodes record; ``on_success(ep)``
    takes each successful episode as it ends, and the kept one drops its frames (they are
    written by then, and would otherwise pile up in memory).  ``env``: run on this one
    (default: a fresh ``make_task_env(task)``).  ``workers`` > 1 runs the seeds in that many
    processes, each with its own env, and takes their episodes in seed order: the same
    episodes as one process (each seed's expert and env are seeded by it), sooner.
    """
    from tqdm import tqdm

    if workers > 1 and (expert_factory is not None or (camera_factory is not None and not eval_only)):
        raise ValueError("workers > 1 runs the task's registered experts on state observations only")
    env = make_task_env(task) if env is None else env
    if expert_factory is None:
        expert_factory = expert_factory_for(_load_expert_class(TASKS[task]["experts"][expert or default_expert(task)]))
    camera = camera_factory(env) if camera_factory is not None and not eval_only else None
    limit = n if eval_only else max_attempts
    kept, attempts, succ = [], 0, 0
    t0 = time.perf_counter()
    bar = tqdm(total=n, desc=f"{task} {'eval' if eval_only else 'demos'}", unit="ep",
               disable=not progress, file=sys.stderr)
    pool = None
    if workers > 1:
        import multiprocessing

        pool = multiprocessing.get_context("spawn").Pool(
            workers, initializer=_worker_init, initargs=(task, expert or default_expert(task)))
        episodes = pool.imap(functools.partial(_worker_rollout, record=not eval_only, perturb=perturb),
                             range(seed, seed + limit))
    else:
        episodes = (rollout(env, expert_factory(env, s), s, record=not eval_only, perturb=perturb, camera=camera)
                    for s in range(seed, seed + limit))
    try:
        while attempts < limit and (eval_only or len(kept) < n):
            ep = next(episodes)
            attempts += 1
            if ep.success:
                succ += 1
                if not eval_only:
                    if on_success is not None:
                        on_success(ep)
                        ep.frames = []
                    kept.append(ep)
            bar.set_postfix(success=f"{succ}/{attempts}", rate=f"{succ / attempts:.0%}",
                            refresh=False)
            bar.update(1 if (eval_only or ep.success) else 0)
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
        if camera is not None:
            camera.close()
    dt = time.perf_counter() - t0
    stats = dict(successes=succ, attempts=attempts, seconds=dt,
                 sec_per_episode=dt / max(attempts, 1), env=env)
    return kept, stats


_WORKER: dict = {}


def _worker_init(task: str, expert: str) -> None:
    _WORKER.update(env=make_task_env(task),
                   factory=expert_factory_for(_load_expert_class(TASKS[task]["experts"][expert])))


def _worker_rollout(s: int, record: bool, perturb: float) -> Episode:
    env = _WORKER["env"]
    return rollout(env, _WORKER["factory"](env, s), s, record=record, perturb=perturb)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--env", choices=sorted(TASKS), default="Relocate",
                        help="Adroit task (default Relocate)")
    parser.add_argument("--n", type=int, default=100,
                        help="successful episodes wanted (with --eval-only: seeds to evaluate)")
    parser.add_argument("--seed", type=int, default=0, help="first seed; attempt i uses seed+i")
    parser.add_argument("--out", default=None,
                        help="Minari datasets root (MINARI_DATASETS_PATH); default: minari's own")
    parser.add_argument("--max-attempts", type=int, default=None,
                        help="give up after this many seeds (default 3*n + 10)")
    parser.add_argument("--eval-only", action="store_true",
                        help="only measure the success rate over n seeds; write nothing")
    parser.add_argument("--expert", choices=EXPERTS, default=None,
                        help="observed (default; Pen: planner): actions a pure function of the observation, learnable; "
                             "timed: the first expert (step-counter phases, hidden integrators), a hard-to-clone baseline; "
                             "multimodal (Relocate, Door, Hammer): observed, with the approach (and Relocate's carry) bending to a "
                             "side drawn at random, two modes for the same observation; planner (Pen): sampling-based MPC (MPPI) on the "
                             "simulator's state (rnrdp_sim.demos.adroit_pen)")
    parser.add_argument("--dataset-id", default=None,
                        help="Minari dataset id (default rnrdp/<task>/<expert>-v0)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing dataset with the same id")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    parser.add_argument("--workers", type=int, default=1,
                        help="run the seeds in this many processes (state obs only; the same episodes, in seed order)")
    parser.add_argument("--perturb", type=float, default=0.0,
                        help="DART-style: execute the expert's action plus N(0, PERTURB^2) noise, record the clean "
                             "action (default 0: none)")
    parser.add_argument("--obs", choices=("state", "rgb", "rgbd"), default="state",
                        help="state (default): the env's state obs; rgb / rgbd: camera frames plus the robot's "
                             "joint positions only (rnrdp_sim.demos.adroit_visual)")
    parser.add_argument("--camera", default="vil_camera", help="MuJoCo camera for --obs rgb|rgbd (vil_camera, fixed)")
    parser.add_argument("--size", type=int, default=84, help="image side in pixels for --obs rgb|rgbd (default 84)")
    parser.add_argument("--compression", choices=("none", "gzip", "lzf"), default="none",
                        help="HDF5 compression of the frames (default none)")
    from .learnability import add_check_arguments  # --check, --check-minutes, --check-seeds

    add_check_arguments(parser)


def run(args) -> int:
    task = args.env
    n = int(args.n)
    max_attempts = args.max_attempts if args.max_attempts is not None else 3 * n + 10
    perturb = float(getattr(args, "perturb", 0.0))
    if not 0.0 <= perturb <= 1.0:
        raise SystemExit(f"--perturb must be in [0, 1] (a noise std in action units), got {perturb}")
    args.expert = args.expert or default_expert(task)
    if args.expert not in TASKS[task]["experts"]:
        raise SystemExit(f"{task} has no {args.expert} expert (it has: {', '.join(TASKS[task]['experts'])})")
    if getattr(args, "obs", "state") != "state":
        if int(getattr(args, "workers", 1)) > 1:
            raise SystemExit(f"--workers runs state demos only (--obs {args.obs} renders in one process)")
        from .adroit_visual import run_visual

        return run_visual(args, n, max_attempts, perturb)
    kept, st = collect(task, n, int(args.seed), int(max_attempts), eval_only=args.eval_only,
                       progress=not getattr(args, "no_progress", False), perturb=perturb, expert=args.expert,
                       workers=max(1, int(getattr(args, "workers", 1))))
    rate = st["successes"] / max(st["attempts"], 1)
    print(f"{TASKS[task]['env_id']} ({args.expert} expert): success rate {rate:.1%} "
          f"({st['successes']}/{st['attempts']} attempts, seeds {args.seed}.."
          f"{int(args.seed) + st['attempts'] - 1}), "
          f"{st['sec_per_episode']:.2f} s per episode ({st['seconds']:.1f} s total)")
    if args.eval_only:
        return 0
    if not kept:
        print("no successful episode: nothing written", file=sys.stderr)
        return 1
    dataset_id = args.dataset_id or dataset_id_for(task, args.expert)
    path = write_dataset(kept, st["env"], dataset_id, args.out, task, overwrite=args.overwrite,
                         expert=args.expert)
    print(f"wrote {len(kept)} successful episodes to {path} (dataset id {dataset_id})")
    print(f"train on it: rnrdp-train --data {path} --task {task} --policy rnrdp --out {task.lower()}-rnrdp.pt"
          f"  (--policy dp for Diffusion Policy; --size cpu|paper: rnrdp-train --help)")
    if len(kept) < n:
        print(f"only {len(kept)} of {n} requested episodes succeeded within "
              f"{max_attempts} attempts", file=sys.stderr)
        return 2
    if getattr(args, "check", False):  # learnability check on the dataset just written
        from .learnability import check_after_write

        return check_after_write(args, path, task)
    return 0


def main(argv=None) -> int:  # standalone entry: python -m rnrdp_sim.demos.adroit
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
