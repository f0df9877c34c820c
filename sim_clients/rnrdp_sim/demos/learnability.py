"""Learnability check for Adroit and ManiSkill3 RollBall demos: can a plain MLP regressor clone them?

``rnrdp-demos adroit ... --check`` (after writing) and ``rnrdp-demos check --data PATH``
train a small regressor ``obs(t) -> action(t)`` on the demonstrations for a wall-clock
budget, run it closed loop in the real Adroit env on held-out seeds and print its
success beside the expert's on the same seeds::

    learnability: MLP regressor 14/20 held-out seeds (70%), expert 20/20; fit mse 3.1e-05,
    held-out mse 4.0e-04, 12000 iterations in 180 s

It is a diagnostic for the demos (are the expert's actions a function of what a policy
observes?), not a policy to ship.  The regressor sees one observation, as a ``T_o = 1``
policy would; a low fit MSE with a low closed-loop rate means the actions depend on
something the observation does not show (timers, integrators) or that small errors
compound off the demonstrated states.

Everything is seeded (episode split, weights, batches; the env by its seeds), so two runs
with the same iteration count give the same numbers.  A time budget makes the count
depend on the machine; ``max_iters`` (``--iters``) fixes it.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Optional, Union

import numpy as np

OBS_MIN_RANGE = 0.02  # normaliser span floor for observations, where the normaliser takes one
_SPEC_RE = re.compile(r"\brnrdp_sim\.demos\.[A-Za-z_][\w.]*:[A-Za-z_]\w*")
ExpertArg = Union[None, str, Callable]


# ----------------------------------------------------------------------------
# Tasks: Adroit's (rnrdp_sim.demos.adroit) and the ManiSkill3 ones (rnrdp_sim.demos.ms3)
# ----------------------------------------------------------------------------
def known_tasks() -> dict:
    """Task name -> its ``env_id``, default ``expert`` spec and (ManiSkill3) ``control_mode``."""
    from .adroit import TASKS as ADROIT
    from .ms3 import TASKS as MS3

    return {**ADROIT, **MS3}


def _family(task: str):
    """The module that makes ``task``'s env and runs its expert."""
    from . import adroit, ms3

    return ms3 if task in ms3.TASKS else adroit


# ----------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------
def resolve_dataset(path: Union[str, Path], task: Optional[str] = None) -> Path:
    """The dataset at ``path``: a Minari dataset directory, its ``main_data.hdf5``, a
    datasets root (``--out`` of ``rnrdp-demos adroit``) holding ``task``'s default id, or a
    ManiSkill ``trajectory.h5`` or the directory holding it (``--out`` of ``rnrdp-demos ms3``)."""
    from .adroit import dataset_id_for

    p = Path(path)
    if p.is_dir() and not (p / "data" / "main_data.hdf5").is_file() and not (p / "main_data.hdf5").is_file():
        if (p / "trajectory.h5").is_file():
            return p / "trajectory.h5"
        if task is not None and (p / dataset_id_for(task) / "data" / "main_data.hdf5").is_file():
            return p / dataset_id_for(task)
    return p


def _metadata_path(dataset: Path) -> Optional[Path]:
    for cand in (dataset / "data" / "metadata.json", dataset / "metadata.json",
                 dataset.parent / "metadata.json"):
        if cand.is_file():
            return cand
    return None


def recorded_expert(dataset: Union[str, Path]) -> Optional[str]:
    """The ``module:Class`` spec of the expert a dataset's metadata names, if it names one.

    Looks for an ``expert`` key first, then for a ``rnrdp_sim.demos.<module>:<Class>``
    string anywhere in ``metadata.json`` (algorithm name, description ...)."""
    meta = _metadata_path(Path(dataset))
    if meta is None:
        return None
    try:
        text = meta.read_text()
        d = json.loads(text)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if isinstance(d, dict) and isinstance(d.get("expert"), str) and ":" in d["expert"]:
        return d["expert"]
    m = _SPEC_RE.search(text)
    return m.group(0) if m else None


def split_episodes(n: int, holdout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded split of ``n`` episode indices into (train, held-out); ``round(holdout * n)``
    held out, at least one when ``n >= 2`` and ``holdout > 0``, never all."""
    k = int(round(holdout * n))
    if holdout > 0 and n >= 2:
        k = max(k, 1)
    k = min(k, n - 1)
    perm = np.random.default_rng([int(seed), 0x1EA4]).permutation(n)
    return np.sort(perm[k:]), np.sort(perm[:k])


def _pairs(episodes) -> tuple[np.ndarray, np.ndarray]:
    """obs ``(N, C_o)`` and actions ``(N, C_a)``: each action with the observation it answered."""
    obs = np.concatenate([e.obs[: len(e.actions)] for e in episodes]).astype(np.float32)
    act = np.concatenate([e.actions for e in episodes]).astype(np.float32)
    return obs, act


def _fit_normalizer(data, min_range: Optional[float]):
    """``MinMaxNormalizer.fit(data (N, C))``, with a span floor where ``fit`` takes one."""
    from rnrdp.normalizer import MinMaxNormalizer

    if min_range is not None:
        try:
            params = inspect.signature(MinMaxNormalizer.fit).parameters
        except (TypeError, ValueError):
            params = {}
        if "min_range" in params:
            return MinMaxNormalizer.fit(data, min_range=min_range)
    return MinMaxNormalizer.fit(data)


# ----------------------------------------------------------------------------
# Model
# ----------------------------------------------------------------------------
def make_mlp(obs_dim: int, act_dim: int, hidden: int = 512):
    """``(B, C_o) -> (B, C_a)``: Linear-Mish-Linear-Mish-Linear, normalised units."""
    import torch.nn as nn

    return nn.Sequential(
        nn.Linear(obs_dim, hidden), nn.Mish(),
        nn.Linear(hidden, hidden), nn.Mish(),
        nn.Linear(hidden, act_dim),
    )


def _mse(net, x, y, chunk: int = 8192) -> float:
    """Mean squared error of ``net(x (N, C_o))`` against ``y (N, C_a)``, all elements."""
    import torch

    if len(x) == 0:
        return float("nan")
    total = 0.0
    with torch.no_grad():
        for i in range(0, len(x), chunk):
            total += float(((net(x[i:i + chunk]) - y[i:i + chunk]) ** 2).sum())
    return total / (len(x) * y.shape[1])


class RegressorPolicy:
    """Raw obs ``(C_o,)`` float -> action ``(C_a,)`` float32 in [-1, 1]."""

    def __init__(self, net, obs_norm, act_norm):
        self.net, self.obs_norm, self.act_norm = net, obs_norm, act_norm

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            x = self.obs_norm.normalize(torch.as_tensor(np.asarray(obs, np.float32))[None])
            y = self.net(x).clamp(-1.0, 1.0)
            a = self.act_norm.unnormalize(y)[0].numpy()
        return np.clip(a, -1.0, 1.0).astype(np.float32)


# ----------------------------------------------------------------------------
# Closed loop
# ----------------------------------------------------------------------------
def run_policy(env, act: Callable[[np.ndarray], np.ndarray], seed: int) -> bool:
    """One episode from ``env.reset(seed=seed)`` with ``act(obs (C_o,)) -> (C_a,)``;
    True when ``info["success"]`` held at any step."""
    obs, _ = env.reset(seed=int(seed))
    ok = False
    while True:
        obs, _, term, trunc, info = env.step(act(obs))
        ok = ok or bool(info.get("success", False))
        if term or trunc:
            return ok


def _expert_factory(expert: ExpertArg, task: str, dataset: Optional[Path]) -> tuple[Callable, str]:
    """``(env, seed) -> expert`` and its name, from a factory, a ``module:Class`` spec, the
    dataset's recorded expert, or the task's default."""
    from .adroit import _load_expert_class, expert_factory_for

    TASKS = known_tasks()
    if callable(expert):
        return expert, getattr(expert, "__name__", type(expert).__name__)
    spec = expert or (recorded_expert(dataset) if dataset is not None else None)
    if spec:
        try:
            cls = _load_expert_class(spec)
        except (ImportError, AttributeError, ValueError):
            if expert:  # asked for explicitly: say so
                raise ValueError(f"expert {spec!r} is not an importable module:Class") from None
            spec, cls = TASKS[task]["expert"], _load_expert_class(TASKS[task]["expert"])
    else:
        spec = TASKS[task]["expert"]
        cls = _load_expert_class(spec)
    return expert_factory_for(cls), spec


def expert_successes(task: str, seeds: Iterable[int], expert_factory: Callable) -> list[bool]:
    """The expert's success on each of ``seeds`` (``adroit.rollout``, nothing recorded)."""
    from . import ms3
    from .adroit import make_task_env, rollout

    if task in ms3.TASKS:
        return ms3.expert_successes(task, seeds, expert_factory)
    env = make_task_env(task)
    try:
        return [bool(rollout(env, expert_factory(env, s), int(s), record=False).success) for s in seeds]
    finally:
        env.close()


# ----------------------------------------------------------------------------
# The check
# ----------------------------------------------------------------------------
def check_learnability(dataset_dir_or_file, task: str, minutes: Optional[float] = 3.0,
                       seeds: Iterable[int] = range(7000, 7020), hidden: int = 512, seed: int = 0,
                       progress: bool = True, *, max_iters: Optional[int] = None,
                       batch_size: int = 256, lr: float = 1e-3, holdout: float = 0.1,
                       expert_factory: ExpertArg = None, expert: bool = True,
                       obs_min_range: Optional[float] = OBS_MIN_RANGE) -> dict:
    """Train ``C_o -> hidden -> hidden -> C_a`` on the demos, run it on ``seeds``.

    Training: Adam (``lr``), batches of ``batch_size`` (obs(t), action(t)) pairs, MSE in
    min-max normalised units ([-1, 1] per dimension), until ``minutes`` of wall clock or
    ``max_iters`` iterations, whichever comes first (at least one must be given).
    ``holdout`` of the episodes (seeded split) is kept out of training for the held-out MSE.
    ``expert_factory``: ``(env, seed) -> expert``, a ``module:Class`` spec, or None for the
    expert the dataset's metadata names (else ``TASKS[task]["expert"]``); ``expert=False``
    skips the expert's rollouts.

    Returns a dict: ``successes``/``episodes`` (regressor, closed loop on ``seeds``),
    ``success_rate``, ``expert_successes``/``expert_episodes`` (None when skipped),
    ``fit_mse`` (training pairs), ``heldout_mse`` (held-out episodes; NaN with none),
    ``mean_mse`` (training pairs, predicting the mean action: the floor to beat),
    ``iterations``, ``seconds`` (training), ``eval_seconds``, ``train_episodes``,
    ``heldout_episodes``, ``transitions``, ``seeds``, ``seed_success``, ``expert``,
    ``dataset``, ``task``, ``env_id``.
    """
    import torch
    from tqdm import tqdm

    from rnrdp.data import check_task, load_demos

    TASKS = known_tasks()
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r} (one of {', '.join(sorted(TASKS))})")
    make_task_env = _family(task).make_task_env
    if minutes is None and max_iters is None:
        raise ValueError("give a time budget (minutes) or max_iters")
    if minutes is not None and not minutes > 0:
        raise ValueError(f"minutes must be > 0, got {minutes}")
    if max_iters is not None and max_iters < 1:
        raise ValueError(f"max_iters must be >= 1, got {max_iters}")
    seeds = [int(s) for s in seeds]
    path = resolve_dataset(dataset_dir_or_file, task)
    demos = load_demos(path)
    check_task(demos, TASKS[task]["env_id"], TASKS[task].get("control_mode"))
    dataset_dir = path if path.is_dir() else path.parent
    if expert:  # resolved first, so a bad expert spec fails before minutes of training
        factory, exp_name = _expert_factory(expert_factory, task, dataset_dir)

    # --- data, split by episode, normalised on the training episodes
    train_idx, held_idx = split_episodes(len(demos.episodes), holdout, seed)
    o_tr, a_tr = _pairs([demos.episodes[i] for i in train_idx])
    obs_norm = _fit_normalizer(torch.from_numpy(o_tr), obs_min_range)
    act_norm = _fit_normalizer(torch.from_numpy(a_tr), None)
    x_tr = obs_norm.normalize(torch.from_numpy(o_tr))
    y_tr = act_norm.normalize(torch.from_numpy(a_tr))
    if len(held_idx):
        o_he, a_he = _pairs([demos.episodes[i] for i in held_idx])
        x_he = obs_norm.normalize(torch.from_numpy(o_he))
        y_he = act_norm.normalize(torch.from_numpy(a_he))
    else:
        x_he = y_he = torch.zeros(0, demos.obs_dim)

    # --- train
    torch.manual_seed(int(seed))
    gen = torch.Generator().manual_seed(int(seed))
    net = make_mlp(demos.obs_dim, demos.act_dim, hidden)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    budget = None if minutes is None else 60.0 * float(minutes)
    bar = tqdm(total=max_iters if max_iters is not None else int(math.ceil(budget)),
               unit="it" if max_iters is not None else "s", desc=f"{task} regressor",
               disable=not progress, file=sys.stderr, leave=False)
    n, it, shown = len(x_tr), 0, 0
    t0 = time.perf_counter()
    try:
        while True:
            elapsed = time.perf_counter() - t0
            if (max_iters is not None and it >= max_iters) or (budget is not None and elapsed >= budget):
                break
            idx = torch.randint(0, n, (min(batch_size, n),), generator=gen)
            loss = torch.nn.functional.mse_loss(net(x_tr[idx]), y_tr[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            it += 1
            if progress and it % 50 == 0:
                now = it if max_iters is not None else min(int(elapsed), bar.total)
                bar.update(now - shown)
                shown = now
                bar.set_postfix(loss=f"{loss.item():.2e}", it=it, refresh=False)
    finally:
        bar.close()
    train_s = time.perf_counter() - t0
    net.eval()
    fit_mse = _mse(net, x_tr, y_tr)
    heldout_mse = _mse(net, x_he, y_he)
    mean_mse = float(((y_tr - y_tr.mean(0)) ** 2).mean())

    # --- closed loop, the regressor then the expert, on the same seeds
    t1 = time.perf_counter()
    policy = RegressorPolicy(net, obs_norm, act_norm)
    env = make_task_env(task)
    try:
        ok = [run_policy(env, policy, s) for s in tqdm(seeds, desc=f"{task} regressor eval", unit="ep",
                                                         disable=not progress, file=sys.stderr, leave=False)]
    finally:
        env.close()
    exp_ok = None
    if expert:
        exp_ok = expert_successes(task, seeds, factory)
    else:
        exp_name = None
    eval_s = time.perf_counter() - t1
    return dict(
        task=task, env_id=TASKS[task]["env_id"], dataset=str(path),
        successes=int(sum(ok)), episodes=len(seeds),
        success_rate=(sum(ok) / len(seeds)) if seeds else float("nan"),
        seed_success=ok, seeds=seeds,
        expert=exp_name,
        expert_successes=None if exp_ok is None else int(sum(exp_ok)),
        expert_episodes=None if exp_ok is None else len(seeds),
        fit_mse=fit_mse, heldout_mse=heldout_mse, mean_mse=mean_mse,
        iterations=it, seconds=train_s, eval_seconds=eval_s,
        train_episodes=len(train_idx), heldout_episodes=len(held_idx),
        transitions=int(demos.num_transitions),
    )


def format_result(r: dict) -> str:
    """The one-line summary ``rnrdp-demos ... --check`` prints."""
    rate = f"{r['success_rate']:.0%}" if r["episodes"] else "n/a"
    line = f"learnability: MLP regressor {r['successes']}/{r['episodes']} held-out seeds ({rate})"
    if r.get("expert_successes") is not None:
        line += f", expert {r['expert_successes']}/{r['expert_episodes']}"
    line += (f"; fit mse {r['fit_mse']:.1e}, held-out mse {r['heldout_mse']:.1e} "
             f"(mean-action mse {r['mean_mse']:.1e}), {r['iterations']} iterations in {r['seconds']:.0f} s")
    return line


# ----------------------------------------------------------------------------
# CLI: `rnrdp-demos check` and the `--check` flags of `rnrdp-demos adroit`
# ----------------------------------------------------------------------------
def parse_seeds(text: str) -> list[int]:
    """``"7000:7020"`` (half-open range) or ``"7000,7003,7010"`` -> list of seeds."""
    t = str(text).strip()
    try:
        if ":" in t:
            a, b = t.split(":")
            seeds = list(range(int(a), int(b)))
        else:
            seeds = [int(s) for s in t.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"seeds must be A:B or a comma list of integers, got {text!r}") from None
    if not seeds:
        raise ValueError(f"seeds {text!r} name no seed")
    return seeds


def add_check_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--check`` flags of ``rnrdp-demos adroit``."""
    parser.add_argument("--check", action="store_true",
                        help="after writing, train an MLP regressor on the demos and report its closed-loop "
                             "success on held-out seeds beside the expert's (rnrdp_sim.demos.learnability)")
    parser.add_argument("--check-minutes", type=float, default=3.0,
                        help="--check: training budget in minutes of wall clock (default 3)")
    parser.add_argument("--check-seeds", default="7000:7020",
                        help="--check: held-out seeds, A:B or a comma list (default 7000:7020)")


def check_after_write(args, path, task: str) -> int:
    """``rnrdp-demos adroit --check``: the check on the dataset just written at ``path``."""
    try:
        seeds = parse_seeds(args.check_seeds)
        r = check_learnability(path, task, minutes=float(args.check_minutes), seeds=seeds,
                               seed=int(getattr(args, "seed", 0)),
                               progress=not getattr(args, "no_progress", False))
    except (ValueError, OSError) as exc:
        print(f"rnrdp-demos adroit --check: {exc}", file=sys.stderr)
        return 1
    print(format_result(r), flush=True)
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``rnrdp-demos check``."""
    parser.add_argument("--data", required=True,
                        help="Minari dataset directory, its main_data.hdf5, or the datasets root "
                             "(--out of rnrdp-demos adroit); or a ManiSkill3 trajectory.h5 / its directory "
                             "(--out of rnrdp-demos ms3)")
    parser.add_argument("--env", choices=sorted(known_tasks()), default=None,
                        help="Adroit or ManiSkill3 task (default: from the dataset's env id)")
    parser.add_argument("--minutes", type=float, default=3.0, help="training budget, wall clock (default 3)")
    parser.add_argument("--iters", type=int, default=None,
                        help="stop after this many iterations (with --minutes: whichever comes first)")
    parser.add_argument("--seeds", default="7000:7020",
                        help="held-out seeds for the closed-loop runs, A:B or a comma list (default 7000:7020)")
    parser.add_argument("--hidden", type=int, default=512, help="MLP width (default 512)")
    parser.add_argument("--seed", type=int, default=0, help="training seed: split, weights, batches (default 0)")
    parser.add_argument("--expert-class", default=None,
                        help="module:Class of the expert to compare with (default: the one the dataset's "
                             "metadata names, else the task's default expert)")
    parser.add_argument("--no-expert", action="store_true", help="skip the expert's rollouts")
    parser.add_argument("--json", default=None, help="also write the result dict here")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bars")


def _task_for(data: Path) -> str:
    from rnrdp.data import load_demos

    from .adroit import TASKS as ADROIT
    from .adroit import dataset_id_for

    TASKS = known_tasks()
    if data.is_dir() and not (data / "data" / "main_data.hdf5").is_file():
        found = [t for t in ADROIT if (data / dataset_id_for(t) / "data" / "main_data.hdf5").is_file()]
        if len(found) == 1:
            return found[0]
        if found:
            raise ValueError(f"{data} holds datasets for {', '.join(found)}: pass --env")
    env_id = load_demos(resolve_dataset(data), max_episodes=1).env_id
    for t, cfg in TASKS.items():
        if cfg["env_id"] == env_id:
            return t
    raise ValueError(f"{data}: env id {env_id!r} is not a task the check knows ({', '.join(TASKS)}); pass --env")


def run(args) -> int:
    from rnrdp.data import DatasetError

    try:
        seeds = parse_seeds(args.seeds)
        if args.minutes is not None and not args.minutes > 0:
            raise ValueError(f"--minutes must be > 0, got {args.minutes}")
        if args.hidden < 1:
            raise ValueError(f"--hidden must be >= 1, got {args.hidden}")
        data = Path(args.data)
        if not data.exists():
            raise ValueError(f"{data}: no such file or directory")
        task = args.env or _task_for(data)
        r = check_learnability(data, task, minutes=args.minutes, seeds=seeds, hidden=args.hidden,
                               seed=args.seed, progress=not args.no_progress, max_iters=args.iters,
                               expert_factory=args.expert_class, expert=not args.no_expert)
    except (ValueError, DatasetError, OSError) as exc:
        print(f"rnrdp-demos check: {exc}", file=sys.stderr)
        return 1
    print(format_result(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=1) + "\n")
    return 0
