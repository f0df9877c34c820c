"""Evaluate a checkpoint in this process, without a server: ``rnrdp-client --ckpt PATH``.

All episodes run in lock-step, one env each, and every control step is ONE batched
``Policy.act`` over the episodes still running, exactly as the batching server would
serve them as concurrent sessions (a session's actions do not depend on its batch).  It
is the quick way to score a checkpoint during a study: 50 Relocate episodes cost about as
much as 400 batched forwards instead of 20,000 round trips.  Latency is not measured here
(there is no transport); ``rnrdp-client --server`` is the deployment-faithful path.

Episode ``i`` resets its env with seed ``seed + i`` and its policy session with the same
seed, as ``rnrdp-client --server`` does.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np


@dataclass(frozen=True)
class EvalResult:
    model: str
    env_id: str
    episodes: int
    successes: int
    returns: list[float]
    first_success: list[int | None]
    nfe_per_action: float
    seconds: float
    # episodes in which each of the env's stage flags (:func:`rnrdp_sim.envs.phase_flags`)
    # was ever true: how far the failures got
    phases: dict[str, int] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return self.successes / max(self.episodes, 1)

    def to_dict(self) -> dict[str, Any]:
        from rnrdp_sim.metrics import wilson_interval

        lo, hi = wilson_interval(self.successes, self.episodes)
        return {
            "model": self.model,
            "env_id": self.env_id,
            "mode": "in-process lock-step",
            "episodes": self.episodes,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "success_ci95": [lo, hi],
            "return_mean": float(np.mean(self.returns)) if self.returns else None,
            "first_success": self.first_success,
            "nfe_per_action": self.nfe_per_action,
            "seconds": self.seconds,
            "phases": dict(self.phases),
        }

    def line(self) -> str:
        d = self.to_dict()
        lo, hi = d["success_ci95"]
        return (f"{self.model} on {self.env_id}: success {self.successes}/{self.episodes} "
                f"({self.success_rate:.0%}, 95% CI {lo:.0%}-{hi:.0%}), return {d['return_mean']:.1f}, "
                f"{self.nfe_per_action:g} NFE/action, {self.seconds:.0f} s in process"
                + (f"; episodes that ever had {', '.join(f'{k} {n}' for k, n in self.phases.items())}" if self.phases else ""))


def parse_ckpt_arg(spec: str) -> tuple[str, str | None]:
    """``PATH`` or ``PATH:SAMPLER`` (DP: ``ddpm``, ``ddim8``, ...) -> (path, sampler)."""
    path, sep, sampler = spec.rpartition(":")
    if sep and sampler and "/" not in sampler and not sampler.endswith(".pt"):
        return path, sampler
    return spec, None


def evaluate_checkpoint(
    ckpt: str,
    env_name: str | None = None,
    *,
    episodes: int = 50,
    seed: int = 1000,
    sampler: str | None = None,
    init: str | None = None,
    max_steps: int | None = None,
    batch: int | None = None,
    progress: bool = True,
    obs: str | None = None,
    camera: str | None = None,
    size: int | None = None,
    runtime: str = "torch",
    action_horizon: int | None = None,
) -> EvalResult:
    """Run ``episodes`` closed-loop episodes of the checkpoint's policy in its env.

    ``sampler`` (DP and SDP: ``ddpm`` / ``ddimN``; CP: ``cmN``; DP-EDM: ``heunN``, default
    ``heun80``) as for ``rnrdp-serve``; ``init`` (RNR-DP):
    ``ladder`` or ``noise``.  ``batch``: episodes per lock-step group (default: all).
    A visual checkpoint's env renders the cameras its obs spec names; ``obs`` / ``camera``
    / ``size`` (``rnrdp-client --obs --camera --size``) must then agree with it.
    ``runtime``: what runs the forward, as ``rnrdp-serve --runtime`` (:mod:`rnrdp.runtime`);
    ValueError when it cannot run or fails its check against torch.  ``action_horizon``
    (DP, CP, DP-EDM): the ``T_a`` actions executed per plan, as ``rnrdp-serve
    --dp-action-horizon`` (default: the checkpoint's)."""
    import torch

    from rnrdp.checkpoint import build_policy, load_checkpoint
    from rnrdp_server.config import EDM_SAMPLERS, default_name, parse_sampler, sampler_misfit  # the server's own names
    from rnrdp_sim.envs import resolve_env

    ck = load_checkpoint(ckpt)
    kwargs: dict[str, Any] = {}
    smp = None
    if sampler is None and ck.config.kind == "edm":
        sampler = EDM_SAMPLERS  # as rnrdp-serve serves it: heun80, named <task>-edm-heun80
    if sampler is not None:
        if ck.config.kind == "rnrdp":
            raise ValueError(f"{ckpt} is an RNR-DP checkpoint: a sampler ({sampler!r}) applies to DP, SDP and CP only")
        smp = parse_sampler(sampler)
        kind = ck.config.kind
        if kind in ("sdp", "cp", "edm") and smp.execution != "sync":
            raise ValueError(f"{ckpt} is an {kind.upper()} checkpoint: {sampler!r} is a Diffusion Policy execution")
        want = sampler_misfit(kind, smp)
        if want is not None:
            raise ValueError(f"{ckpt} is {'an' if kind == 'edm' else 'a'} {kind} checkpoint: it takes {want}, "
                             f"not {sampler!r}")
        kwargs.update(smp.policy_kwargs())
    ta = None
    if action_horizon is not None:
        if ck.config.kind in ("rnrdp", "sdp"):
            raise ValueError(f"{ckpt} is {'an RNR-DP' if ck.config.kind == 'rnrdp' else 'a Streaming Diffusion Policy'} "
                             "checkpoint: --action-horizon applies to DP, CP and DP-EDM only")
        own = ck.config.action_horizon
        try:  # the network does not depend on T_a: only how much of each plan is executed
            ck = dataclasses.replace(ck, config=dataclasses.replace(ck.config, action_horizon=action_horizon))
        except ValueError as e:
            raise ValueError(f"{ckpt}: --action-horizon {action_horizon}: {e}") from None
        ta = action_horizon if action_horizon != own else None
    if init is not None:
        if ck.config.kind != "rnrdp":
            raise ValueError(f"{ckpt} is a DP checkpoint: --init applies to RNR-DP only")
        kwargs["init"] = init
    policy = build_policy(ck, device="cpu", compile=True, **kwargs)
    if runtime != "torch":
        from rnrdp.runtime import RuntimeUnavailable, apply_runtime

        try:
            info = apply_runtime(policy, runtime, checkpoint=ckpt)
        except RuntimeUnavailable as e:
            raise ValueError(str(e)) from None
        if info.runtime != runtime:
            raise ValueError(info.note)
    spec = resolve_env(env_name or ck.config.env_id, max_episode_steps=max_steps or ck.config.max_episode_steps)
    make = _env_factory(policy, spec, obs, camera, size)
    # the name rnrdp-serve would give it (door-rgb-rnrdp, relocate-dp-ddim8)
    name = default_name(ck.config.task, ck.config.kind, smp, ta, obs_mode=ck.config.obs_mode)
    batch = batch or episodes
    successes, returns, firsts = 0, [], []
    phases: dict[str, int] = {}
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"{name} in process", unit="ep")
    try:
        for start in range(0, episodes, batch):
            seeds = list(range(seed + start, seed + min(episodes, start + batch)))
            ever: list[set[str]] = [set() for _ in seeds]

            def on_step(i: int, t: int, out, ever=ever) -> None:
                for k, v in out.flags.items():
                    phases.setdefault(k, 0)
                    if v:
                        ever[i].add(k)

            res = run_group(policy, spec, make, seeds, torch, on_step=on_step)
            for e in ever:
                for k in e:
                    phases[k] += 1
            for ok, ret, first in res:
                successes += ok
                returns.append(ret)
                firsts.append(first)
            if bar is not None:
                bar.update(len(seeds))
                bar.set_postfix(success=f"{successes}/{len(returns)}")
    finally:
        if bar is not None:
            bar.close()
    return EvalResult(name, spec.env_id, episodes, successes, returns, firsts,
                      float(policy.nfe_per_action()), time.perf_counter() - t0, phases)


def _env_factory(policy, spec, obs: str | None, camera: str | None, size: int | None):
    """``make(spec) -> env`` giving the observations ``policy`` takes; ValueError (one line)
    when ``obs`` / ``camera`` / ``size`` ask for something else."""
    from rnrdp_sim.envs import make_env
    from rnrdp_sim.visual import (
        format_spec, make_camera_env, obs_choice_from_spec, obs_spec_for, obs_spec_of_model, spec_mismatch,
    )

    meta = {"obs_dim": policy.cfg.obs_dim}
    if hasattr(policy, "obs_spec"):
        meta["obs_spec"] = policy.obs_spec()
    want = obs_spec_of_model(meta)
    choice = obs_choice_from_spec(want, spec.family, obs, camera, size)
    if choice is None and (camera is not None or size is not None):
        raise ValueError("--camera and --size go with --obs rgb|rgbd (or a visual checkpoint)")
    got = {"state": ((policy.cfg.obs_dim,), "float32")}
    if choice is not None:
        got = obs_spec_for(policy.cfg.obs_dim, choice)
    diff = spec_mismatch(want, got)
    if diff:
        fit = obs_choice_from_spec(want, spec.family)
        raise ValueError(f"the checkpoint takes {format_spec(want)}; {choice or '--obs state'} gives {format_spec(got)} "
                         f"({diff}): run with {fit or '--obs state'}")
    return (lambda s: make_env(s)) if choice is None else (lambda s: make_camera_env(s, choice))


def batch_obs(obs: Sequence[Any], torch) -> Any:
    """The policy's input for one lock-step: ``(B, C)`` float32, or for camera envs
    ``{"state": (B, C) float32, "<cam>_rgb": (B, H, W, 3) uint8, ...}`` (frames as rendered)."""
    if isinstance(obs[0], dict):
        return {k: torch.from_numpy(np.stack([o[k] for o in obs])) for k in obs[0]}
    return torch.from_numpy(np.stack(obs).astype(np.float32))


def run_group(policy, spec, make_env, seeds: Sequence[int], torch, *, policy_seeds: Sequence[int] | None = None,
              on_step=None) -> list[tuple[bool, float, int | None]]:
    """One lock-step group: env ``i`` reset with ``seeds[i]``, its session with
    ``policy_seeds[i]`` (default the same); ``on_step(i, t, out)`` sees every env step.
    Returns ``(success, return, first success step)`` per episode."""
    envs = [make_env(spec) for _ in seeds]
    try:
        obs = [e.reset(s) for e, s in zip(envs, seeds)]
        state = policy.new_state(list(seeds if policy_seeds is None else policy_seeds))
        n = len(seeds)
        done = np.zeros(n, bool)
        ok = np.zeros(n, bool)
        ret = np.zeros(n)
        first: list[int | None] = [None] * n
        t = 0
        while not done.all():
            # finished episodes keep a row in the batch (their actions are dropped), so the
            # running ones keep their state rows in place
            actions, _ = policy.act(state, batch_obs(obs, torch))
            actions = actions.numpy()
            for i, env in enumerate(envs):
                if done[i]:
                    continue
                out = env.step(actions[i])
                if on_step is not None:
                    on_step(i, t, out)
                obs[i] = out.obs
                ret[i] += out.reward
                if out.success and not ok[i]:
                    ok[i], first[i] = True, t
                done[i] = out.terminated or out.truncated
            t += 1
        return [(bool(ok[i]), float(ret[i]), first[i]) for i in range(n)]
    finally:
        for e in envs:
            e.close()
