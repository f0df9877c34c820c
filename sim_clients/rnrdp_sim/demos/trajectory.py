"""Scripted-expert demos written in ManiSkill's trajectory layout (``rnrdp-demos ms2`` and
``ms3``): ``trajectory.h5`` with ``traj_<i>`` groups (``obs`` T+1 x obs_dim, ``actions``
T x act_dim, per-step ``success`` / ``terminated`` / ``truncated``) and ``trajectory.json``
with ``env_info`` and ``episodes``, which :func:`rnrdp.data.load_demos` reads."""

from __future__ import annotations

import json
import time
from pathlib import Path

NAME = "trajectory"


def collect(env, expert, name: str, n: int, seed: int, max_attempts: int, progress: bool,
            perturb: float = 0.0) -> tuple[list[dict], int, float]:
    """``expert``'s episodes on ``env`` from ``seed`` on until ``n`` succeed or ``max_attempts``
    ran, with a progress bar named after the task ``name``: (successful episodes, each with
    ``obs``, ``actions``, ``seed``; attempts; seconds)."""
    from rnrdp_sim.expert_rollout import run_episode

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc=f"expert {name}", unit="demo", dynamic_ncols=True)
    eps: list[dict] = []
    attempts, t0 = 0, time.perf_counter()
    try:
        while len(eps) < n and attempts < max_attempts:
            obs, actions, ok = run_episode(env, expert, seed, perturb=perturb)
            attempts += 1
            if ok:
                eps.append({"obs": obs, "actions": actions, "seed": seed})
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.set_postfix(success=f"{len(eps)}/{attempts}")
            seed += 1
    finally:
        if bar is not None:
            bar.close()
    return eps, attempts, time.perf_counter() - t0


def write_trajectory(out: Path, env_id: str, env, eps: list[dict], source: str, extra: dict,
                     env_kwargs: dict | None = None) -> Path:
    """``out/trajectory.h5`` + ``.json`` for the successful episodes ``eps`` (each with
    ``obs``, ``actions``, ``seed``) of ``env`` (its ``max_episode_steps``, ``control_mode``);
    ``source`` names the expert, ``extra`` adds top-level json keys.  The ``.h5`` path."""
    import h5py

    h5_path = out / f"{NAME}.h5"
    with h5py.File(h5_path, "w") as h5:
        for i, ep in enumerate(eps):
            g = h5.create_group(f"traj_{i}")
            g.create_dataset("obs", data=ep["obs"])
            g.create_dataset("actions", data=ep["actions"])
            steps = len(ep["actions"])
            succ = [False] * (steps - 1) + [True]
            g.create_dataset("success", data=succ)
            g.create_dataset("terminated", data=succ)
            g.create_dataset("truncated", data=[False] * steps)
    meta = {
        "env_info": {
            "env_id": env_id,
            "max_episode_steps": env.max_episode_steps,
            "env_kwargs": {"obs_mode": "state", "control_mode": env.control_mode, **(env_kwargs or {})},
        },
        "source_type": "scripted",
        "source_desc": f"rnrdp's scripted {env_id} expert ({source}), successful episodes only",
        **extra,
        "episodes": [
            {"episode_id": i, "episode_seed": ep["seed"], "reset_kwargs": {"seed": ep["seed"]},
             "control_mode": env.control_mode, "elapsed_steps": len(ep["actions"]), "success": True}
            for i, ep in enumerate(eps)
        ],
    }
    with open(h5_path.with_suffix(".json"), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")
    return h5_path
