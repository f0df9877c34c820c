"""Does a served model fit an env?  Env id, control mode, obs and action dims must agree."""

from __future__ import annotations

from typing import Any, Sequence

from rnrdp_sim.envs import EnvSpec, SimEnv


class ModelMismatch(ValueError):
    """The served model was trained for another env; the message lists what differs."""


def _norm(x: Any) -> str | None:
    return None if x in (None, "", "None") else str(x).strip().lower()


def spec_problems(meta: dict[str, Any], spec: EnvSpec) -> list[str]:
    """What the model's metadata contradicts in the env spec (before the env is built)."""
    probs = []
    m_env = _norm(meta.get("env_id"))
    if m_env is not None and m_env != spec.env_id.lower():
        probs.append(f"env id: the model was trained on {meta.get('env_id')}, the env is {spec.env_id}")
    m_cm, e_cm = _norm(meta.get("control_mode")), _norm(spec.control_mode)
    if m_cm is not None and e_cm is not None and m_cm != e_cm:
        probs.append(f"control mode: the model outputs {meta.get('control_mode')} actions, the env runs {spec.control_mode}")
    return probs


def env_problems(meta: dict[str, Any], env: SimEnv) -> list[str]:
    """What the model's metadata contradicts in the live env."""
    probs = spec_problems(meta, env.spec)
    m_cm, e_cm = _norm(meta.get("control_mode")), _norm(env.control_mode)
    if m_cm is not None and e_cm is not None and m_cm != e_cm:
        msg = f"control mode: the model outputs {meta.get('control_mode')} actions, the env runs {env.control_mode}"
        if not any(p.startswith("control mode") for p in probs):
            probs.append(msg)
    for key, live in (("obs_dim", env.obs_dim), ("action_dim", env.action_dim)):
        want = meta.get(key)
        if want is None:
            probs.append(f"{key}: the model does not declare it")
        elif int(want) != int(live):
            what = "observations" if key == "obs_dim" else "actions"
            probs.append(f"{key}: the model takes {want}-dim {what}, {env.spec.env_id} has {live}")
    return probs


def mismatch_message(meta: dict[str, Any], target: str, problems: Sequence[str]) -> str:
    name = meta.get("name", "?")
    lines = [f"model {name!r} does not fit {target}:"] + [f"  - {p}" for p in problems]
    lines.append("Serve a checkpoint trained for this env (rnrdp-serve --ckpt ...), or pick another with --model.")
    return "\n".join(lines)


def choose_model(models: Sequence[dict[str, Any]], spec: EnvSpec, requested: str | None) -> dict[str, Any]:
    """The requested model, or the one served model whose env fits ``spec``."""
    if not models:
        raise ModelMismatch("the server serves no models")
    names = [str(m.get("name")) for m in models]
    if requested is not None:
        for m in models:
            if str(m.get("name")) == requested:
                probs = spec_problems(m, spec)
                if probs:
                    raise ModelMismatch(mismatch_message(m, spec.env_id, probs))
                return m
        raise ModelMismatch(f"the server has no model {requested!r}; it serves: {', '.join(names)}")
    fits = [m for m in models if not spec_problems(m, spec)]
    if len(fits) == 1:
        return fits[0]
    if not fits:
        if len(models) == 1:
            raise ModelMismatch(mismatch_message(models[0], spec.env_id, spec_problems(models[0], spec)))
        served = "; ".join(f"{m.get('name')} ({m.get('env_id')}, {m.get('control_mode')})" for m in models)
        raise ModelMismatch(f"none of the served models fits {spec.env_id}: {served}")
    raise ModelMismatch(
        f"several served models fit {spec.env_id} ({', '.join(str(m.get('name')) for m in fits)}); pick one with --model"
    )
