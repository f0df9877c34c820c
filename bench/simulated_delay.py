"""Inference delay in lock-step: success against a delay of ``d`` control steps, without a clock.

    .venv/bin/python bench/simulated_delay.py --env Relocate --episodes 100 --seed 1000 --delays 0,1,2,3,4 \\
        --models relay=checkpoints/relocate-rnrdp,sync=checkpoints/relocate-dp:ddim8,\\
async=checkpoints/relocate-dp:ddim8-async,rtc=checkpoints/relocate-dp:ddim8-rtc --png delay.png --json delay.json

The RTC paper's simulated benchmark, here for every served execution: an action computed from
the observation of step ``t`` reaches the robot at step ``t + d``. Replayed deterministically,
so the curve is the algorithms' and not this machine's (the real-time sweeps,
``bench/delay_sweep.py``, add what a forward costs). Per model, by what it is served as:

* **RNR-DP** (no sampler): every act sees the observation of ``d`` steps before
  (``o_max(0, t - d)``): one action per step, each ``d`` steps stale.
* **RNR-DP ``:lookahead``**: the same stale observations, and each act executes the buffer's
  plan for the step it acts on, slot ``d``'s clean estimate (:mod:`rnrdp.relay_lookahead`).
* **A chunked policy served synchronously** (``:ddim8``, ``:cm1``, ``:heun8``, ...): every
  plan after the first holds the last action for ``d`` steps, then its chunk runs from its
  first action (``bench/late_replan.py``'s replay with ``h = d``).
* **DP ``-async`` and ``-rtc``**: served with ``delay_steps = d``: the next chunk starts,
  on the observation of its start, when ``d`` queued actions are left, and takes over ``d``
  steps later from its ``d``-th action; RTC also guides it towards those ``d`` actions
  (:mod:`rnrdp.dp_async`). ``d = 0`` is the synchronous policy; a ``d`` past
  :func:`rnrdp.dp_async.max_delay` (``T_a`` at most) has no cell.

The first act of an episode is on time for every model (a robot starts once its first plan
is there). Prints success per model and delay with 95% Wilson intervals, all episodes of a
cell batched.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from late_replan import run as run_held  # noqa: E402

from rnrdp.checkpoint import build_policy, load_checkpoint  # noqa: E402
from rnrdp.dp_async import max_delay  # noqa: E402
from rnrdp_server.config import parse_sampler  # noqa: E402
from rnrdp_sim.envs import resolve_env  # noqa: E402
from rnrdp_sim.inprocess import _env_factory, batch_obs, parse_ckpt_arg  # noqa: E402
from rnrdp_sim.metrics import wilson_interval  # noqa: E402


def run_stale(policy, spec, make, seeds: list[int], d: int, envs: list | None = None) -> int:
    """Successes over ``seeds`` (one lock-step group) when every act after the first sees the
    observation of ``d`` steps before.  ``envs`` as :func:`late_replan.run`'s."""
    own = envs is None
    envs = [make(spec) for _ in seeds] if own else envs
    try:
        seen = [[e.reset(s)] for e, s in zip(envs, seeds)]  # every observation of each episode so far
        state = policy.new_state(seeds)
        n = len(seeds)
        done, ok = np.zeros(n, bool), np.zeros(n, bool)
        while not done.all():
            view = [h[max(0, len(h) - 1 - d)] for h in seen]
            actions = policy.act(state, batch_obs(view, torch))[0].numpy()
            for i, env in enumerate(envs):
                if done[i]:
                    continue
                out = env.step(actions[i])
                seen[i].append(out.obs)
                ok[i] |= bool(out.success)
                done[i] = out.terminated or out.truncated
        return int(ok.sum())
    finally:
        for e in envs if own else ():
            e.close()


def how_served(kind: str, sampler: str | None) -> str:
    """``"stale"`` (RNR-DP), ``"ahead"`` (RNR-DP ``:lookahead``), ``"held"`` (a chunked policy
    served synchronously) or the DP execution ``"async"`` / ``"rtc"``."""
    if kind == "rnrdp":
        if sampler not in (None, "lookahead"):
            raise SystemExit(f"an RNR-DP checkpoint takes no sampler here, or :lookahead (got {sampler!r})")
        return "ahead" if sampler else "stale"
    execution = parse_sampler(sampler).execution if sampler else "sync"
    return "held" if execution == "sync" else execution


def cell_policy(ck, sampler: str | None, how: str, d: int):
    """The policy of one (model, delay) cell: ``d`` is a setting of the async policies."""
    if how == "ahead":
        return build_policy(ck, device="cpu", compile=True, execution="lookahead", lookahead=d)
    kw = parse_sampler(sampler).policy_kwargs() if sampler else {}
    if how in ("async", "rtc"):
        if d == 0:
            kw.pop("execution")  # no delay: the synchronous policy
        else:
            kw["delay_steps"] = d
    return build_policy(ck, device="cpu", compile=True, **kw)


class EnvPool:
    """One env per episode, per task, made once and reset by its seed in every cell: a
    ManiSkill3 env takes about 0.7 s to make here, 70 s a cell of 100 episodes otherwise.
    Env ``i`` is always reset with the run's seed ``i`` (a PushT env reset with one seed after
    another seed's episode does not replay a fresh one).  On Adroit that replays a fresh env
    exactly.  On the ManiSkill3 tasks a reused env drifts over a run: the same policy's
    ``d = 0`` cell, run as two models, scored 59% and 60% on RollBall and 29% and 32% on PushT
    (100 episodes, after 8-12 cells); fresh envs replayed 40 PushT episodes exactly twice.  ``--fresh-envs`` makes
    every cell's envs anew."""

    def __init__(self):
        self._envs: dict[str, list] = {}

    def get(self, spec, make, n: int, key: str = "state") -> list:
        """``n`` envs of ``spec`` giving ``key`` observations (``make`` builds more)."""
        envs = self._envs.setdefault(f"{spec.env_id}/{key}", [])
        while len(envs) < n:
            envs.append(make(spec))
        return envs[:n]

    def close(self) -> None:
        for envs in self._envs.values():
            for e in envs:
                e.close()
        self._envs.clear()


def cell(ck, sampler: str | None, how: str, spec, seeds: list[int], d: int, pool: EnvPool | None = None) -> int:
    """Successes of one (model, delay) cell."""
    policy = cell_policy(ck, sampler, how, d)
    make = _env_factory(policy, spec, None, None, None)
    envs = pool.get(spec, make, len(seeds), ck.config.obs_mode) if pool is not None else None
    if how in ("stale", "ahead"):
        return run_stale(policy, spec, make, seeds, d, envs)
    return run_held(policy, spec, make, seeds, d if how == "held" else 0, late_nfe=2, envs=envs)[0]


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Success (95% Wilson CI as error bars) against ``d``, one curve per model."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    names = list(dict.fromkeys(r["model"] for r in rows))
    for i, name in enumerate(names):
        pts = sorted((r["delay_steps"], r) for r in rows if r["model"] == name)
        x = [d + (i - (len(names) - 1) / 2) * 0.06 for d, _ in pts]
        s = [100 * r["success_rate"] for _, r in pts]
        err = [[max(0.0, v - 100 * r["ci95"][0]) for v, (_, r) in zip(s, pts)],  # max: rounding at 0% and 100%
               [max(0.0, 100 * r["ci95"][1] - v) for v, (_, r) in zip(s, pts)]]
        ax.errorbar(x, s, yerr=err, marker="o", capsize=4, label=name)
    ax.set_xticks(sorted({r["delay_steps"] for r in rows}))
    ax.set_xlabel("inference delay d (control steps)")
    ax.set_ylabel("success (%), 95% Wilson CI")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def row_line(name: str, how: str, by_delay: dict, delays: list[int]) -> str:
    """One model's line: a cell per delay (``by_delay``: d -> row), or why it has none."""
    cells = []
    for d in delays:
        r = by_delay.get(d)
        if r is None:
            cells.append("d > its max")  # the skipped actions and the next T_a no longer fit a chunk
        else:
            lo, hi = r["ci95"]
            cells.append(f"{100 * r['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]")
    return f"{name:12s} {how:9s} " + " ".join(f"{c:>14s}" for c in cells)


def header(episodes: int, seed: int, delays: list[int]) -> str:
    return (f"inference delay in lock-step: {episodes} episodes from seed {seed}; an action computed from step t's "
            f"observation acts at t + d\n{'model':12s} {'served as':9s} " + " ".join(f"{'d = ' + str(d):>14s}" for d in delays))


def render(paths: list[str], png: str | None, env: str | None = None, names: list[str] | None = None) -> int:
    """``--render``: the table (and plot) of earlier runs' JSON files, their rows in order
    (only the models ``names``, in that order, when given)."""
    runs = [json.loads(Path(p).read_text()) for p in paths]
    rows = [r for run in runs for r in run["rows"]]
    if names:
        missing = [n for n in names if not any(r["model"] == n for r in rows)]
        if missing:
            raise SystemExit(f"--render: no model {', '.join(missing)} in {', '.join(paths)}")
        rows = [r for n in names for r in rows if r["model"] == n]
    if len({(run["episodes"], run["seed"]) for run in runs}) != 1:
        raise SystemExit("--render: the files were run on different episodes or seeds; their cells do not compare")
    delays = sorted({r["delay_steps"] for r in rows})
    print(header(runs[0]["episodes"], runs[0]["seed"], delays))
    for name in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == name]
        print(row_line(name, mine[0]["served_as"], {r["delay_steps"]: r for r in mine}, delays))
    if png:
        plot(rows, Path(png), title(rows, runs[0]["episodes"], env))
        print(f"plot: {png}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default=None, help="task (default: each checkpoint's; with --render, the plot's title)")
    ap.add_argument("--models", help="NAME=CKPT[:SAMPLER],... (module docstring); with --render: NAME,... to show")
    ap.add_argument("--render", metavar="JSON[,JSON]", help="no runs: print (and --png) the cells of earlier --json files")
    ap.add_argument("--delays", default="0,1,2,3,4", help="delays d in control steps, comma-separated")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--max-steps", type=int, default=None, help="override the episode length (quick runs)")
    ap.add_argument("--fresh-envs", action="store_true",
                    help="make every cell's envs anew: exact replays on ManiSkill3 (reused ones drift by a few "
                         "episodes in 100), about 0.7 s an env there")
    ap.add_argument("--json", default=None, help="write the cells here")
    ap.add_argument("--png", default=None, help="plot success against d here")
    args = ap.parse_args(argv)
    if args.render:
        return render(args.render.split(","), args.png, args.env, args.models.split(",") if args.models else None)
    if not args.models:
        raise SystemExit("simulated_delay: give --models NAME=CKPT[:SAMPLER],... (or --render JSON files)")
    torch.set_num_threads(1)
    delays = [int(x) for x in args.delays.split(",")]
    if any(d < 0 for d in delays):
        raise SystemExit(f"--delays must be >= 0, got {args.delays!r}")
    seeds = list(range(args.seed, args.seed + args.episodes))
    print(header(args.episodes, args.seed, delays))
    logging.getLogger("mani_skill").setLevel(logging.ERROR)  # a render-device warning per env made, otherwise
    rows, pool = [], EnvPool()
    try:
        rows = run_models(args, delays, seeds, None if args.fresh_envs else pool)
    finally:
        pool.close()
    if args.json:
        Path(args.json).write_text(json.dumps({"episodes": args.episodes, "seed": args.seed, "rows": rows}, indent=1))
    if args.png:
        plot(rows, Path(args.png), title(rows, args.episodes))
        print(f"plot: {args.png}")
    return 0


def run_models(args, delays: list[int], seeds: list[int], pool: EnvPool | None) -> list[dict]:
    """Every model's cells, each model's line printed once its cells are done."""
    rows = []
    for item in args.models.split(","):
        name, spec_s = item.split("=", 1)
        path, sampler = parse_ckpt_arg(spec_s)
        ck = load_checkpoint(path)
        how = how_served(ck.config.kind, sampler)
        spec = resolve_env(args.env or ck.config.env_id, max_episode_steps=args.max_steps or ck.config.max_episode_steps)
        mine = {}
        for d in delays:
            if how in ("async", "rtc") and d > max_delay(ck.config.pred_horizon, ck.config.obs_horizon,
                                                         ck.config.action_horizon):
                continue
            k = cell(ck, sampler, how, spec, seeds, d, pool)
            mine[d] = {"model": name, "checkpoint": spec_s, "env": spec.name, "served_as": how, "delay_steps": d,
                       "successes": k,
                       "episodes": len(seeds), "success_rate": k / len(seeds), "ci95": list(wilson_interval(k, len(seeds)))}
        rows += mine.values()
        print(row_line(name, how, mine, delays), flush=True)
    return rows


def title(rows: list[dict], episodes: int, env: str | None = None) -> str:
    envs = env or ", ".join(dict.fromkeys(r["env"] for r in rows if r.get("env")))
    return f"{envs + ': ' if envs else ''}inference delay in lock-step, {episodes} episodes a cell"


if __name__ == "__main__":
    raise SystemExit(main())
