"""Camera rendering cost: Adroit through MuJoCo's offscreen renderer (EGL and OSMesa) beside
ManiSkill3 rgb / rgbd observations (SAPIEN on lavapipe), at the same image sizes, in one run.

    .venv/bin/python bench/bench_render.py [--sizes 64 84 128] [--steps 15]

Each (simulator, GL backend) runs in its own interpreter, since MuJoCo fixes its GL
backend at import.  Per row: the median ms of one control step with its frames
(Adroit: ``env.step`` + :class:`rnrdp_sim.cameras.MujocoCamera.render`; ManiSkill3:
``env.step`` with ``obs_mode=rgb|rgbd``, whose observation is the rendered frame), the
median of the state-only step on the same env, their ratio, and the ratio to Adroit Door
rgb 84x84 on EGL.  ``--model-defaults`` also times Adroit with the model's own shadow map
and multisampling (what ``MujocoCamera`` switches off).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ADROIT = ["Door", "Relocate"]
MS3 = ["PushT", "StackCube"]


def _median_ms(fn, steps: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def measure_adroit(sizes: list[int], steps: int, model_defaults: bool) -> list[dict]:
    import numpy as np

    from rnrdp_sim.cameras import DEFAULT_CAMERA, MujocoCamera, default_gl
    from rnrdp_sim.envs import make_env, resolve_env

    backend = default_gl()
    rows = []
    for name in ADROIT:
        env = make_env(resolve_env(name))
        env.reset(0)
        rng = np.random.default_rng(0)
        u = env._env.unwrapped

        def step():
            if env.step(rng.uniform(env.action_low, env.action_high)).truncated:
                env.reset(1)

        state_ms = _median_ms(step, steps * 4)
        for size in sizes:
            for mode in ("rgb", "rgbd"):
                cam = MujocoCamera(u.model, DEFAULT_CAMERA["adroit"], size, mode)
                ms = _median_ms(lambda: (step(), cam.render(u.data)), steps)
                cam.close()
                rows.append(dict(sim="adroit", backend=backend, env=name, size=size, mode=mode,
                                 step_ms=ms, state_ms=state_ms))
        if model_defaults:
            import mujoco

            env.close()
            env = make_env(resolve_env(name))  # a fresh model: the camera above edited its quality settings
            env.reset(0)
            u = env._env.unwrapped
            r = mujoco.Renderer(u.model, 84, 84)

            def render_defaults():
                r.update_scene(u.data, camera=DEFAULT_CAMERA["adroit"])
                r.render()

            ms = _median_ms(lambda: (step(), render_defaults()), steps)
            r.close()
            rows.append(dict(sim="adroit", backend=backend + " (model shadows+MSAA)", env=name, size=84,
                             mode="rgb", step_ms=ms, state_ms=state_ms))
        env.close()
    return rows


def measure_maniskill(sizes: list[int], steps: int) -> list[dict]:
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401 - registers the envs
    import numpy as np

    from rnrdp_sim.envs import resolve_env

    rows = []
    for name in MS3:
        spec = resolve_env(name)

        def make(**kw):
            env = gym.make(spec.env_id, num_envs=1, sim_backend="cpu", control_mode=spec.control_mode, **kw)
            env.reset(seed=0)
            rng = np.random.default_rng(0)
            space = env.unwrapped.single_action_space
            return env, lambda: env.step(rng.uniform(space.low, space.high).reshape(1, -1))

        env, step = make(obs_mode="state")
        state_ms = _median_ms(step, steps * 4)
        env.close()
        for size in sizes:
            for mode in ("rgb", "rgbd"):
                env, step = make(obs_mode=mode, sensor_configs=dict(width=size, height=size))
                ms = _median_ms(step, steps)
                env.close()
                rows.append(dict(sim="maniskill3", backend="lavapipe", env=name, size=size, mode=mode,
                                 step_ms=ms, state_ms=state_ms))
    return rows


def _child(args: list[str], extra_env: dict) -> list[dict]:
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"), PYTHONPATH=str(ROOT), **extra_env)
    r = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=1800)
    if r.returncode != 0:
        sys.exit(f"bench_render: {' '.join(args)} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 84, 128])
    p.add_argument("--steps", type=int, default=15, help="timed steps per row (state-only rows: 4x)")
    p.add_argument("--gl", nargs="+", default=["egl", "osmesa"], help="MuJoCo GL backends to time")
    p.add_argument("--no-maniskill", action="store_true")
    p.add_argument("--model-defaults", action="store_true",
                   help="also time Adroit 84x84 with the model's shadow map and 8x MSAA")
    p.add_argument("--child", choices=["adroit", "maniskill"], default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    common = ["--sizes", *map(str, a.sizes), "--steps", str(a.steps)]
    if a.child == "adroit":
        print(json.dumps(measure_adroit(a.sizes, a.steps, a.model_defaults)))
        return 0
    if a.child == "maniskill":
        print(json.dumps(measure_maniskill(a.sizes, a.steps)))
        return 0
    rows = []
    for gl in a.gl:
        rows += _child(["--child", "adroit", *common] + (["--model-defaults"] if a.model_defaults else []),
                       {"MUJOCO_GL": gl, "PYOPENGL_PLATFORM": gl})
    if not a.no_maniskill:
        rows += _child(["--child", "maniskill", *common], {})
    ref = next((r["step_ms"] for r in rows if r["sim"] == "adroit" and r["env"] == "Door" and r["size"] == 84
                and r["mode"] == "rgb" and r["backend"] == a.gl[0]), None)
    print(f"{'sim':<11} {'backend':<28} {'env':<10} {'size':>4} {'mode':<5} {'step+frames ms':>14} "
          f"{'state ms':>9} {'x state':>8} {'x Door rgb84 ' + a.gl[0]:>18} {'max Hz':>7}")
    for r in rows:
        rel = f"{r['step_ms'] / ref:.2f}" if ref else "-"
        print(f"{r['sim']:<11} {r['backend']:<28} {r['env']:<10} {r['size']:>4} {r['mode']:<5} {r['step_ms']:>14.2f} "
              f"{r['state_ms']:>9.2f} {r['step_ms'] / r['state_ms']:>8.1f} {rel:>18} {1e3 / r['step_ms']:>7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
