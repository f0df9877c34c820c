"""One frozen, validated config per policy, and the paper's task presets.

Paper symbols map to field names once, here:

* ``f``            -- ``buffer_size``: RNR-DP relay buffer capacity = its DDPM train timesteps.
* ``T_o``          -- ``obs_horizon``: observations the network is conditioned on.
* ``T_p``          -- ``pred_horizon``: Diffusion Policy's predicted chunk length.
* ``T_a``          -- ``action_horizon``: Diffusion Policy's executed actions per chunk.
* ``C_o``, ``C_a`` -- ``obs_dim``, ``action_dim``.

A visual policy also names its camera streams (``image_keys``, each ``<camera>_rgb``
``(H, W, 3)`` uint8 or ``<camera>_depth`` ``(H, W, 1)`` uint16 mm, with ``image_shapes``)
and its image encoder (:mod:`rnrdp.vision`).  A config without image keys -- every
checkpoint written before they existed -- is a state policy.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any

# RNR-DP, Diffusion Policy, Streaming Diffusion Policy (rnrdp.sdp), Consistency Policy (rnrdp.cp), DP-EDM (rnrdp.edm)
POLICY_KINDS = ("rnrdp", "dp", "sdp", "cp", "edm")
CP_TEACHERS = ("dp", "edm")  # the kinds a Consistency Policy is distilled from
PRECISIONS = ("auto", "fp32", "bf16")  # training compute precision (rnrdp.train.device.resolve_precision)
PAD_MODES = ("delta", "repeat")  # how action windows are padded past an episode's end
IMAGE_ENCODERS = ("small", "resnet18")  # rnrdp.vision.build_backbone
IMAGE_CHANNELS = {"rgb": 3, "depth": 1}  # channels per image kind (rnrdp.data.frames.IMAGE_DTYPES)


class ConfigError(ValueError):
    pass


@dataclass(frozen=True)
class TaskPreset:
    """A row of the paper's Tables 7, 10 and 12 (state policies)."""

    name: str
    env_id: str
    control_mode: str | None
    obs_dim: int | None
    action_dim: int | None
    max_episode_steps: int
    buffer_size: int  # f
    action_horizon: int  # DP's T_a
    pad_mode: str
    control_hz: float


TASKS: dict[str, TaskPreset] = {
    t.name.lower(): t
    for t in [
        TaskPreset("PushT", "PushT-v1", "pd_ee_delta_pose", 31, None, 100, 32, 1, "delta", 20.0),
        TaskPreset("RollBall", "RollBall-v1", "pd_ee_delta_pos", 44, 4, 80, 4, 4, "delta", 20.0),
        TaskPreset("StackCube", "StackCube-v1", "pd_ee_delta_pos", 48, 4, 200, 84, 8, "delta", 20.0),
        TaskPreset("StackCube-v0", "StackCube-v0", "pd_ee_delta_pos", 55, 4, 200, 84, 8, "delta", 20.0),
        TaskPreset("TurnFaucet", "TurnFaucet-v0", "pd_ee_delta_pose", 43, 7, 200, 64, 8, "delta", 20.0),
        TaskPreset(
            "PushChair", "PushChair-v1", "base_pd_joint_vel_arm_pd_joint_vel", 131, 20, 200, 56, 8, "repeat", 20.0
        ),
        TaskPreset("PickCube", "PickCube-v1", "pd_ee_delta_pos", None, 4, 100, 32, 8, "delta", 20.0),
        TaskPreset("PushCube", "PushCube-v1", "pd_ee_delta_pos", None, 4, 100, 32, 8, "delta", 20.0),
        TaskPreset("Door", "AdroitHandDoor-v1", None, 39, 28, 300, 74, 8, "repeat", 100.0),
        TaskPreset("Pen", "AdroitHandPen-v1", None, 45, 24, 200, 4, 8, "repeat", 100.0),
        TaskPreset("Hammer", "AdroitHandHammer-v1", None, 46, 26, 400, 32, 8, "repeat", 100.0),
        TaskPreset("Relocate", "AdroitHandRelocate-v1", None, 39, 30, 400, 84, 8, "repeat", 100.0),
    ]
}


def custom_task(name: str, env_id: str, control_mode: str | None = None, pad_mode: str = "repeat") -> TaskPreset:
    """A task outside the paper's tables: your own env, with mid-range defaults (f = 32)."""
    return TaskPreset(name, env_id, control_mode, None, None, 200, 32, 8, pad_mode, 20.0)


def get_task(name: str) -> TaskPreset:
    """Look a task up by short name (``Relocate``) or env id (``AdroitHandRelocate-v1``)."""
    key = name.lower()
    if key in TASKS:
        return TASKS[key]
    for t in TASKS.values():
        if t.env_id.lower() == key:
            return t
    raise ConfigError(f"unknown task {name!r}; known: {', '.join(t.name for t in TASKS.values())}")


@dataclass(frozen=True)
class PolicyConfig:
    """Everything needed to rebuild a policy; stored verbatim in every checkpoint."""

    kind: str  # "rnrdp" | "dp" | "sdp" | "cp" | "edm"
    obs_dim: int
    action_dim: int
    task: str = "custom"
    env_id: str | None = None
    control_mode: str | None = None
    obs_horizon: int = 2  # T_o
    buffer_size: int = 84  # f (rnrdp)
    pred_horizon: int = 16  # T_p (dp, cp, edm); the buffer's length (sdp)
    action_horizon: int = 8  # T_a (dp, cp, edm); the chunk, executed per plan (sdp)
    num_train_steps_dp: int = 100  # DP's (and SDP's, CP's) DDPM train timesteps; unused by edm (continuous sigma)
    prediction_type: str = "epsilon"  # edm: unused, kept at the default (EDM's preconditioning fixes the target)
    step_embed_dim: int = 64
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    full_res_skip: bool = False  # see rnrdp.model: off = Diffusion Policy's exact UNet
    pad_mode: str = "repeat"
    max_episode_steps: int | None = None
    control_hz: float | None = None
    # Cameras (visual policies; empty = a state policy).  image_shapes[i] is (H, W, C) of
    # image_keys[i]; image_crop (h, w) is the encoder's input size (random crops in
    # training, the centre crop when serving; None = the whole frame).
    image_keys: tuple[str, ...] = ()
    image_shapes: tuple[tuple[int, int, int], ...] = ()
    image_encoder: str = "small"
    image_crop: tuple[int, int] | None = None
    image_feature_dim: int = 64  # per camera: 2 x spatial-softmax keypoints
    depth_max_mm: float = 2000.0  # depth frames are clipped to [0, this] before scaling to [-1, 1]
    # kind cp: the teacher's formulation, which the student's chain follows: "dp" (DDPM's 100
    # discrete levels, rnrdp.cp) or "edm" (EDM's continuous sigma, as Consistency Policy's paper)
    cp_teacher: str = "dp"

    def __post_init__(self) -> None:
        object.__setattr__(self, "down_dims", tuple(int(d) for d in self.down_dims))
        # JSON gives lists back: the frozen config holds tuples (hashable, compares equal)
        object.__setattr__(self, "image_keys", tuple(self.image_keys))
        object.__setattr__(self, "image_shapes", tuple(tuple(s) for s in self.image_shapes))
        if self.image_crop is not None:
            object.__setattr__(self, "image_crop", tuple(self.image_crop))
        problems = []
        if self.kind not in POLICY_KINDS:
            problems.append(f"kind={self.kind!r} (expected one of {POLICY_KINDS})")
        for name in ("obs_dim", "action_dim", "obs_horizon", "buffer_size", "pred_horizon", "action_horizon"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                problems.append(f"{name}={v!r} (expected an int >= 1)")
        if self.kind in ("dp", "cp", "edm") and isinstance(self.action_horizon, int) and isinstance(self.pred_horizon, int):
            if self.obs_horizon - 1 + self.action_horizon > self.pred_horizon:
                problems.append(
                    f"obs_horizon - 1 + action_horizon = {self.obs_horizon - 1 + self.action_horizon} > "
                    f"pred_horizon={self.pred_horizon} (the executed actions must fit in the chunk)"
                )
        if self.kind == "sdp":
            problems += self._sdp_problems()
        if self.prediction_type not in ("epsilon", "sample", "v_prediction"):
            problems.append(
                f"prediction_type={self.prediction_type!r} (expected 'epsilon', 'sample' or 'v_prediction')"
            )
        elif (self.kind == "edm" or self.cp_teacher == "edm") and self.prediction_type != "epsilon":
            problems.append(f"prediction_type={self.prediction_type!r} (an edm network's target is fixed by EDM's "
                            "preconditioning: leave prediction_type at its default)")
        if self.cp_teacher not in CP_TEACHERS:
            problems.append(f"cp_teacher={self.cp_teacher!r} (expected one of {CP_TEACHERS})")
        elif self.cp_teacher != "dp" and self.kind != "cp":
            problems.append(f"cp_teacher={self.cp_teacher!r} is for kind cp, not kind {self.kind!r}")
        if self.pad_mode not in PAD_MODES:
            problems.append(f"pad_mode={self.pad_mode!r} (expected one of {PAD_MODES})")
        if not self.down_dims or any(d < 1 or d % self.n_groups for d in self.down_dims):
            problems.append(f"down_dims={self.down_dims!r} (each must be a positive multiple of n_groups={self.n_groups})")
        if self.step_embed_dim < 2 or self.step_embed_dim % 2:
            problems.append(f"step_embed_dim={self.step_embed_dim!r} (expected an even int >= 2)")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            problems.append(f"kernel_size={self.kernel_size!r} (expected an odd int >= 1)")
        problems += self._image_problems()
        if problems:
            raise ConfigError("invalid PolicyConfig: " + "; ".join(problems))

    def _sdp_problems(self) -> list[str]:
        tp, ta, k = self.pred_horizon, self.action_horizon, self.num_train_steps_dp
        if not all(isinstance(v, int) and v >= 1 for v in (tp, ta, k)):
            return []  # reported with the other ints
        if tp % ta or tp // ta < 2:
            return [f"pred_horizon={tp}, action_horizon={ta} (SDP's buffer must hold at least 2 whole chunks of "
                    "action_horizon actions)"]
        if k % (tp // ta):
            return [f"num_train_steps_dp={k} (must split evenly over the {tp // ta} chunks of the buffer)"]
        return []

    def _image_problems(self) -> list[str]:
        keys, shapes, out = self.image_keys, self.image_shapes, []
        if not all(isinstance(k, str) for k in keys):
            return [f"image_keys={keys!r} (expected strings)"]
        if len(set(keys)) != len(keys) or "state" in keys:
            out.append(f"image_keys={keys!r} (must be distinct and not 'state')")
        if len(shapes) != len(keys):
            return out + [f"image_shapes={shapes!r} (expected one (H, W, C) per image key {keys!r})"]
        for k, shp in zip(keys, shapes):
            kind = next((n for n in IMAGE_CHANNELS if k.endswith("_" + n) and len(k) > len(n) + 1), None)
            if kind is None:
                out.append(f"image key {k!r} (must end in '_rgb' or '_depth', e.g. 'base_camera_rgb')")
                continue
            ok = len(shp) == 3 and all(isinstance(x, int) and x >= 1 for x in shp)
            if not ok or shp[2] != IMAGE_CHANNELS[kind]:
                out.append(f"image_shapes[{k!r}]={shp!r} (expected (H, W, {IMAGE_CHANNELS[kind]}) positive ints)")
            elif self.image_crop is not None and len(self.image_crop) == 2 and (
                self.image_crop[0] > shp[0] or self.image_crop[1] > shp[1]
            ):
                out.append(f"image_crop={self.image_crop!r} is larger than {k!r}'s frames {shp[:2]}")
        if self.image_encoder not in IMAGE_ENCODERS:
            out.append(f"image_encoder={self.image_encoder!r} (expected one of {IMAGE_ENCODERS})")
        crop = self.image_crop
        if crop is not None and not (len(crop) == 2 and all(isinstance(x, int) and x >= 8 for x in crop)):
            out.append(f"image_crop={crop!r} (expected (h, w) ints >= 8, or None)")
        f = self.image_feature_dim
        if not isinstance(f, int) or f < 2 or f % 2:
            out.append(f"image_feature_dim={f!r} (expected an even int >= 2: x and y of each keypoint)")
        if not (isinstance(self.depth_max_mm, (int, float)) and math.isfinite(self.depth_max_mm) and self.depth_max_mm > 0):
            out.append(f"depth_max_mm={self.depth_max_mm!r} (expected a number > 0)")
        return out

    @property
    def is_visual(self) -> bool:
        return bool(self.image_keys)

    @property
    def obs_mode(self) -> str:
        """``state``, or what the cameras give: ``rgb``, ``depth`` or ``rgbd`` (any camera with each)."""
        kinds = {k.rsplit("_", 1)[-1] for k in self.image_keys}
        if not kinds:
            return "state"
        return "rgbd" if kinds == {"rgb", "depth"} else kinds.pop()

    @property
    def frame_dim(self) -> int:
        """Width of one frame's conditioning: ``C_o`` plus ``image_feature_dim`` per camera."""
        return self.obs_dim + len(self.image_keys) * self.image_feature_dim

    @property
    def horizon(self) -> int:
        """Length ``L`` of the action sequence the network sees: ``f`` or ``T_p``."""
        return self.buffer_size if self.kind == "rnrdp" else self.pred_horizon

    @property
    def num_chunks(self) -> int:
        """SDP: the chunks ``h = T_p / T_a`` of its buffer (1 for the other kinds)."""
        return self.pred_horizon // self.action_horizon if self.kind == "sdp" else 1

    @property
    def num_train_steps(self) -> int:
        """DDPM train timesteps: ``f`` for RNR-DP, ``num_train_steps_dp`` for the others."""
        return self.buffer_size if self.kind == "rnrdp" else self.num_train_steps_dp

    def replace(self, **changes: Any) -> "PolicyConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["down_dims"] = list(self.down_dims)
        if not self.image_keys:
            # a state policy's dict (and checkpoint) stays exactly what it was before cameras
            for name in _IMAGE_FIELDS:
                del d[name]
        if self.cp_teacher == "dp":
            del d["cp_teacher"]  # likewise every config from before EDM teachers
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "PolicyConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown PolicyConfig fields {unknown}")
        return cls(**d)

    @classmethod
    def for_task(
        cls, task: "str | TaskPreset", kind: str, obs_dim: int | None = None, action_dim: int | None = None, **overrides: Any
    ):
        """Preset for a paper task (or a :func:`custom_task`); dims default to the preset's and
        every field can be overridden."""
        t = task if isinstance(task, TaskPreset) else get_task(task)
        obs_dim = obs_dim if obs_dim is not None else t.obs_dim
        action_dim = action_dim if action_dim is not None else t.action_dim
        if obs_dim is None or action_dim is None:
            raise ConfigError(f"task {t.name} has no preset obs/action dim; pass obs_dim and action_dim")
        base: dict[str, Any] = dict(
            kind=kind,
            obs_dim=obs_dim,
            action_dim=action_dim,
            task=t.name,
            env_id=t.env_id,
            control_mode=t.control_mode,
            buffer_size=t.buffer_size,
            action_horizon=t.action_horizon,
            pad_mode=t.pad_mode,
            max_episode_steps=t.max_episode_steps,
            control_hz=t.control_hz,
        )
        base.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**base)


_IMAGE_FIELDS = ("image_keys", "image_shapes", "image_encoder", "image_crop", "image_feature_dim", "depth_max_mm")


@dataclass(frozen=True)
class TrainSize:
    """A whole training recipe under one name (``rnrdp-train --size``); each field is what the
    matching flag takes when it is not given.  ``buffer_size`` None = the task preset's f;
    it applies to RNR-DP only (DP keeps its preset T_p / T_a), as does ``rnrdp_loss_weight``
    (DP trains uniform: min-SNR did not help it, 71% vs 73% on Relocate)."""

    name: str
    buffer_size: int | None
    down_dims: tuple[int, ...]
    full_res_skip: bool
    prediction_type: str
    batch_size: int
    iters: int
    lr: float
    rnrdp_loss_weight: str = "uniform"

    def describe(self, kind: str, f: int | None = None) -> str:
        """``UNet 32-64-128 + full-res skip, f = 24, min-SNR loss, batch 64, 12000 iterations,
        lr 5e-4, sample prediction`` (``f``: the f actually used, for a preset one)."""
        unet = "UNet " + "-".join(str(d) for d in self.down_dims) + (" + full-res skip" if self.full_res_skip else "")
        if kind == "rnrdp":
            fv = self.buffer_size if self.buffer_size is not None else f
            horizon = f"f = {fv}" + ("" if self.buffer_size is not None else " (task preset)")
            if self.rnrdp_loss_weight == "min-snr":
                horizon += ", min-SNR loss"
        else:
            horizon = "T_p / T_a from the task preset"
        lr = f"{self.lr:.0e}".replace("e-0", "e-")
        target = "EDM preconditioning" if kind == "edm" else f"{self.prediction_type} prediction"
        return f"{unet}, {horizon}, batch {self.batch_size}, {self.iters} iterations, lr {lr}, {target}"


# ``cpu``: the recipe of the shipped Adroit checkpoints (scripts/train-shipped.sh; RNR-DP
# f = 24 with min-SNR weighting: 67% on Relocate against f = 56 unweighted's 21% at 4000
# iterations; 12000, the shipped budget, took both kinds of both tasks to 92-100%), about
# 35-70 minutes on one CPU core for state demos.  ``paper``: the paper's sizes (GPU-sized; ~1 s/iteration here).
TRAIN_SIZES: dict[str, TrainSize] = {
    "cpu": TrainSize("cpu", 24, (32, 64, 128), True, "sample", 64, 12_000, 5e-4, "min-snr"),
    "paper": TrainSize("paper", None, (64, 128, 256), False, "epsilon", 256, 10_000, 1e-4),
}


LOSS_WEIGHTS = ("uniform", "min-snr")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper Table 9 and REFERENCE.md), validated like PolicyConfig."""

    iters: int = 10_000
    batch_size: int = 256
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    schedule: str = "mixture"  # mixture | linear | random | chunkwise (RNR-DP per-slot levels)
    p_linear: float = 0.4
    schedule_chunk: int = 8  # chunkwise: slots per chunk (SDP's T_a); must divide f
    levels_per: str = "sample"  # sample (paper Algorithm 2) | batch (authors' release)
    # RNR-DP: share of samples trained on a laddering pattern max(j, w) (rnrdp.train.levels);
    # 0 = the paper's schedules only
    p_ladder: float = 0.0
    # Per-element loss weight by noise level: "uniform" (the paper's plain MSE) or "min-snr"
    # (Hang et al. 2023: the weight that makes the loss equal to an x0 loss weighted by
    # min(SNR, snr_gamma)), which stops the nearly-pure-noise slots from dominating the loss.
    loss_weight: str = "uniform"
    snr_gamma: float = 5.0
    # RNR-DP: slot j's loss is weighted slot_decay ** j (normalised to mean 1 over the
    # slots), so the slots nearest execution count more; 1.0 = every slot alike (the paper).
    # Not in the paper: only slot 0 is ever executed, but every slot passes through it.
    slot_decay: float = 1.0
    # Visual policies: the share of training samples whose state window is blanked (set to
    # the normalised range's centre, 0), so the network must also learn to act from its
    # camera; without it the robot's own state can fit the demos alone (rnrdp.train.camera_use).
    state_dropout: float = 0.0
    seed: int = 0
    ckpt_every: int = 1000
    log_every: int = 10
    # Floor on every normaliser dimension's range (rnrdp.normalizer); None = no floor (the
    # normaliser before it existed).  0.02 is rnrdp.normalizer.DEFAULT_MIN_RANGE.
    norm_min_range: float | None = 0.02
    # auto: bf16 autocast where the CPU has AMX-BF16 / AVX512-BF16 or the GPU supports bf16,
    # fp32 otherwise.  Master weights, optimiser state and EMA stay fp32 in every mode.
    precision: str = "auto"
    # End-of-run buffer-use diagnostic (rnrdp.train.diagnostics) on this many windows; 0 = skip.
    diag_windows: int = 256
    # Episodes held out of training (the last ones) for the diagnostic; 0 = train on all and
    # measure on the last training episodes' windows.
    holdout_episodes: int = 0
    # Consistency Policy distillation (rnrdp.train.distill): the teacher's DDIM jump in levels
    # between the two points the student must agree on, and the weight of the plain
    # denoising loss beside the consistency loss.
    cp_skip: int = 10
    cp_dsm_weight: float = 1.0
    # From a DP-EDM teacher: the Karras grid's levels, neighbours joined by one teacher Heun
    # step (Song et al. 2023 distil with N = 18 at this sigma range)
    cp_edm_steps: int = 18

    def __post_init__(self) -> None:
        problems = []
        if self.iters < 1:
            problems.append(f"iters={self.iters}")
        if self.batch_size < 1:
            problems.append(f"batch_size={self.batch_size}")
        if self.lr <= 0:
            problems.append(f"lr={self.lr}")
        if self.schedule not in ("mixture", "linear", "random", "chunkwise"):
            problems.append(f"schedule={self.schedule!r} (expected mixture|linear|random|chunkwise)")
        if self.schedule_chunk < 1:
            problems.append(f"schedule_chunk={self.schedule_chunk} (expected >= 1)")
        if not 0.0 <= self.p_linear <= 1.0:
            problems.append(f"p_linear={self.p_linear}")
        if not 0.0 <= self.p_ladder <= 1.0:
            problems.append(f"p_ladder={self.p_ladder} (expected 0 <= p <= 1)")
        if self.levels_per not in ("sample", "batch"):
            problems.append(f"levels_per={self.levels_per!r} (expected sample|batch)")
        if self.warmup_steps < 0:
            problems.append(f"warmup_steps={self.warmup_steps}")
        if self.loss_weight not in LOSS_WEIGHTS:
            problems.append(f"loss_weight={self.loss_weight!r} (expected {'|'.join(LOSS_WEIGHTS)})")
        if not (math.isfinite(self.snr_gamma) and self.snr_gamma > 0):
            problems.append(f"snr_gamma={self.snr_gamma} (expected > 0)")
        if not (math.isfinite(self.slot_decay) and 0.0 < self.slot_decay <= 1.0):
            problems.append(f"slot_decay={self.slot_decay} (expected 0 < d <= 1)")
        if not (math.isfinite(self.state_dropout) and 0.0 <= self.state_dropout < 1.0):
            problems.append(f"state_dropout={self.state_dropout} (expected 0 <= p < 1)")
        m = self.norm_min_range
        if m is not None and not (isinstance(m, (int, float)) and math.isfinite(m) and m > 0):
            problems.append(f"norm_min_range={m!r} (expected a number > 0, or None for no floor)")
        if self.precision not in PRECISIONS:
            problems.append(f"precision={self.precision!r} (expected one of {'|'.join(PRECISIONS)})")
        if self.diag_windows < 0:
            problems.append(f"diag_windows={self.diag_windows} (expected >= 0)")
        if self.holdout_episodes < 0:
            problems.append(f"holdout_episodes={self.holdout_episodes} (expected >= 0)")
        if not (isinstance(self.cp_skip, int) and self.cp_skip >= 1):
            problems.append(f"cp_skip={self.cp_skip!r} (expected an int >= 1)")
        if not (isinstance(self.cp_edm_steps, int) and self.cp_edm_steps >= 2):
            problems.append(f"cp_edm_steps={self.cp_edm_steps!r} (expected an int >= 2)")
        if not (math.isfinite(self.cp_dsm_weight) and self.cp_dsm_weight >= 0):
            problems.append(f"cp_dsm_weight={self.cp_dsm_weight} (expected >= 0)")
        if problems:
            raise ConfigError("invalid TrainConfig: " + "; ".join(problems))
