"""Env step time on this machine's Vulkan device: ManiSkill3 (.venv) beside ManiSkill2 (.venv-ms2).

    .venv/bin/python bench/bench_env_step.py [--steps 200] [--episodes 3] [--ms2-assets DIR]

Each simulator runs in its own interpreter (sapien 2 and 3 cannot share one), through
the same adapters ``rnrdp-client`` uses, state observations, seeded uniform random
actions, and reports the median and p90 of every ``env.step`` (resets excluded) and the
ratio of each median to ManiSkill3 StackCube-v1's.  TurnFaucet / PushChair use
``--ms2-assets`` (default: stand-in assets written to a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MS3 = ["StackCube", "PushT", "RollBall"]
MS2 = ["StackCube-v0", "TurnFaucet", "PushChair"]


def measure(names: list[str], steps: int, episodes: int) -> list[dict]:
    import numpy as np

    from rnrdp_sim.envs import make_env, resolve_env

    rows = []
    for name in names:
        env = make_env(resolve_env(name))
        rng = np.random.default_rng(0)
        times = []
        for ep in range(episodes):
            env.reset(ep)
            for _ in range(steps):
                a = rng.uniform(env.action_low, env.action_high)
                t = time.perf_counter()
                out = env.step(a)
                times.append((time.perf_counter() - t) * 1e3)
                if out.terminated or out.truncated:
                    env.reset(ep + 1000)
        times.sort()
        d = env.describe()
        rows.append({"name": d["name"], "env_id": d["env_id"], "n": len(times),
                     "median_ms": statistics.median(times), "p90_ms": times[int(0.9 * (len(times) - 1))]})
        env.close()
    return rows


def _child(python: Path, names: list[str], a: argparse.Namespace, env: dict) -> list[dict]:
    cmd = [str(python), __file__, "--child", *names, "--steps", str(a.steps), "--episodes", str(a.episodes)]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env, timeout=1800)
    if r.returncode != 0:
        sys.exit(f"bench_env_step: {python} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--ms2-assets", type=Path, default=None)
    p.add_argument("--child", nargs="+", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        print(json.dumps(measure(a.child, a.steps, a.episodes)))
        return 0
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"), PYTHONPATH=str(ROOT))
    with tempfile.TemporaryDirectory() as tmp:
        assets = a.ms2_assets
        if assets is None:
            assets = Path(tmp)
            subprocess.run([str(ROOT / ".venv-ms2" / "bin" / "rnrdp-demos"), "ms2-assets", "--out", str(assets)],
                           check=True, capture_output=True, cwd=ROOT, env=env)
        rows = _child(ROOT / ".venv" / "bin" / "python", MS3, a, env)
        rows += _child(ROOT / ".venv-ms2" / "bin" / "python", MS2, a, dict(env, MS2_ASSET_DIR=str(assets)))
    base = rows[0]["median_ms"]
    print(f"env step time, {a.episodes} x {a.steps} random-action steps each (median, p90; ratio = median / "
          f"{rows[0]['name']}'s)")
    print(f"{'env':34s} {'env id':16s} {'median ms':>10s} {'p90 ms':>8s} {'ratio':>6s}")
    for r in rows:
        print(f"{r['name']:34s} {r['env_id']:16s} {r['median_ms']:10.2f} {r['p90_ms']:8.2f} {r['median_ms'] / base:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
