"""The policy interface a server drives, shared by RNR-DP and Diffusion Policy.

The unit of work is one network evaluation (NFE) over a stack of sessions::

    policy.observe(state, obs)          # push the newest observation  (B, C_o), or a map
                                        # {"state": (B, C_o), "<cam>_rgb": (B, H, W, 3), ...}
    while policy.needs_forward(state).any():
        sub = sessions that need it     # stacked with State.stack
        policy.forward(sub)             # exactly one NFE for every session in ``sub``
    action = policy.pop_action(state)   # (B, C_a), raw action space

so a server can batch sessions that are in different phases (laddering, relaying,
mid-chunk) into the same forward.  :meth:`Policy.act` does the whole loop in process.

What a scheduler needs to know about a session without knowing the policy's kind comes
from the policy too: :meth:`Policy.step_status` (per row: needs a forward, discards the
head, forwards left before the next action), :meth:`Policy.phase` / :meth:`Policy.progress`
(what ``GET /session`` reports), :attr:`Policy.first_act_nfe`, :attr:`Policy.uses_cuda_graphs`
and :meth:`Policy.share_weights`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Generic, Mapping, TypeVar

import torch
from torch import Tensor

from rnrdp import noise
from rnrdp.config import PolicyConfig
from rnrdp.model import NoiseAwareUnet1D
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.schedule import make_schedule
from rnrdp.state import SessionState
from rnrdp.vision import ImageEncoder

S = TypeVar("S", bound=SessionState)
Obs = Tensor | Mapping[str, Tensor]  # (B, C_o), or {"state": (B, C_o), image key: (B, H, W, C)}


@dataclass(frozen=True)
class StepStatus:
    """Where every row of a ``B``-session state stands, as plain Python lists of length ``B``
    (one tensor-to-list conversion per field, so a scheduler can read it row by row).

    ``needs_forward[i]``: the session must run a forward before it has an action.
    ``discards_head[i]``: the next forward's output is thrown away (RNR-DP laddering), so
    a reset / create that only primes the session is not done yet.
    ``forwards_left[i]``: estimated forwards before the session's next action (at least 1
    while ``needs_forward[i]``; scheduling only, never a promise)."""

    needs_forward: list[bool]
    discards_head: list[bool]
    forwards_left: list[int]


def build_model(cfg: PolicyConfig) -> NoiseAwareUnet1D:
    """The denoiser; a visual config's also carries its image encoder as ``obs_encoder``
    (a submodule, so one state dict holds both: ``obs_encoder.*`` keys).  The encoder runs
    once per observation (:meth:`Policy.observe`), not inside the denoiser's forward, so
    every NFE of a relay step or DDIM chain reuses the frame's features."""
    model = NoiseAwareUnet1D(
        action_dim=cfg.action_dim,
        obs_cond_dim=cfg.obs_horizon * cfg.frame_dim,
        step_embed_dim=cfg.step_embed_dim,
        down_dims=cfg.down_dims,
        kernel_size=cfg.kernel_size,
        n_groups=cfg.n_groups,
        full_res_skip=cfg.full_res_skip,
        fuse_levels=cfg.pred_horizon if cfg.kind == "sdp" else 0,
    )
    if cfg.is_visual:
        model.obs_encoder = ImageEncoder(cfg)
    return model


class Policy(ABC, Generic[S]):
    """A trained denoiser plus its normalisers; holds no session state itself."""

    state_cls: type[S]

    def __init__(
        self,
        cfg: PolicyConfig,
        model: NoiseAwareUnet1D,
        obs_normalizer: MinMaxNormalizer,
        action_normalizer: MinMaxNormalizer,
        device: str | torch.device = "cpu",
    ):
        if obs_normalizer.dim != cfg.obs_dim or action_normalizer.dim != cfg.action_dim:
            raise ValueError(
                f"normalizer dims (obs {obs_normalizer.dim}, action {action_normalizer.dim}) do not match the "
                f"config (obs_dim={cfg.obs_dim}, action_dim={cfg.action_dim})"
            )
        self.cfg = cfg
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.net = self.model  # what forwards call: the module, or its compiled graph
        self.compiled = False
        self.obs_normalizer = obs_normalizer.to(self.device)
        self.action_normalizer = action_normalizer.to(self.device)
        self.schedule = make_schedule(cfg.num_train_steps).to(self.device)

    # -- per-kind behaviour -------------------------------------------------------------
    @abstractmethod
    def _kind_fields(self, batch: int, seed: Tensor, counter: Tensor) -> dict[str, Tensor]:
        """Initial values of the kind-specific state fields."""

    @abstractmethod
    def needs_forward(self, state: S) -> Tensor:
        """``(B,)`` bool: whether the session must run a forward before it has an action."""

    @abstractmethod
    def forward(self, state: S) -> None:
        """Exactly one NFE for every session in ``state`` (all must need one)."""

    @abstractmethod
    def _take_action(self, state: S) -> Tensor:
        """Remove the ready action ``(B, C_a)`` (normalised) from the state."""

    @abstractmethod
    def nfe_per_action(self) -> float:
        """Amortised NFEs per executed action in steady state."""

    @property
    @abstractmethod
    def first_act_nfe(self) -> int:
        """NFEs a fresh session's first act costs (RNR-DP laddering: ``f``; DP: its steps)."""

    def step_status(self, state: S) -> StepStatus:
        """Per row of ``state`` (``B`` sessions): see :class:`StepStatus`.  This default
        suits a policy whose every action costs one forward."""
        nf = self.needs_forward(state).tolist()
        return StepStatus(nf, [False] * len(nf), [1] * len(nf))

    def phase(self, state: S) -> list[str]:
        """Per row: ``"fresh"`` before the first observation, else the kind's own word
        (``"laddering"`` / ``"relaying"`` / ``"chunk"``), as ``GET /session`` reports it."""
        return ["fresh" if not h else self._phase_of_row(state, i) for i, h in enumerate(state.has_obs.tolist())]

    def _phase_of_row(self, state: S, row: int) -> str:
        return self.kind

    def progress(self, state: S) -> list[dict[str, int]]:
        """Per row: the kind's counters ``GET /session`` reports (empty before the first
        observation)."""
        return [{} for _ in range(state.batch_size)]

    background = False  # True: forwards may run between acts (rnrdp.dp_async, rnrdp.relay_pipelined)
    execution = "sync"  # how actions are executed: "sync", DP's "async" / "rtc", RNR-DP's "pipelined" / "lookahead"

    def wants_background(self, state: S) -> Tensor:
        """``(B,)`` bool: the session has a forward to run that no act waits for yet (a
        server runs it between acts).  Never for a policy without :attr:`background`."""
        return torch.zeros(state.batch_size, dtype=torch.bool)

    init: str | None = None  # RNR-DP's initialisation mode ("ladder" / "noise"); None for other kinds

    @property
    def uses_cuda_graphs(self) -> bool:
        """Whether forwards replay captured CUDA graphs (:mod:`rnrdp.cuda_graphs`)."""
        return False

    # -- shared -------------------------------------------------------------------------
    @property
    def kind(self) -> str:
        return self.cfg.kind

    @property
    def net_length(self) -> int:
        """``L``, the length of the sequences the network sees (``f`` or ``T_p``)."""
        return self.cfg.horizon

    def share_weights(self, twin: "Policy") -> None:
        """Run forwards through ``twin``'s network (and its compiled graph or precision
        wrapper): another sampler or ``T_a`` of the same checkpoint costs no second copy."""
        self.net, self.compiled = twin.net, twin.compiled

    def compile_for_inference(self) -> bool:
        """Trace and freeze the network into one TorchScript graph for inference; whether it
        worked (otherwise forwards keep calling the module).

        Why: a forward is a few hundred small ops, and the Python module calls around them
        cost as much as the ops at batch 1 -- the graph runs the same ops without them
        (Relocate-sized relay step at batch 1 in bench/bench_relay_step.py: 6.9 -> 4.9 ms).  Every batch size and
        level layout gives the module's results (checked here on a batch of two with
        per-row levels before the graph is used)."""
        import warnings

        c, L = self.cfg, self.net_length
        dev = self.device
        g = torch.Generator().manual_seed(0)
        example = (torch.randn(1, L, c.action_dim, generator=g).to(dev), torch.arange(L, device=dev)[None],
                   torch.randn(1, c.obs_horizon * c.frame_dim, generator=g).to(dev))
        check = (torch.randn(2, L, c.action_dim, generator=g).to(dev),
                 torch.randint(0, c.num_train_steps, (2, L), generator=g).to(dev),
                 torch.randn(2, c.obs_horizon * c.frame_dim, generator=g).to(dev))
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # tracer notes about shape-dependent Python ints (L is fixed)
                graph = torch.jit.freeze(torch.jit.trace(self.model, example, check_trace=False).eval())
                for _ in range(2):  # the executor optimises on its first calls
                    graph(*example)
                if not torch.allclose(graph(*check), self.model(*check), rtol=1e-4, atol=1e-5):
                    return False
        except Exception:  # noqa: BLE001 - an exotic build without TorchScript: stay eager
            return False
        self.net, self.compiled = graph, True
        return True

    def new_state(self, seeds: list[int] | int = 0) -> S:
        """Fresh state for ``len(seeds)`` sessions (an int means one session)."""
        seeds = [seeds] if isinstance(seeds, int) else list(seeds)
        b, cfg = len(seeds), self.cfg
        seed = torch.tensor(seeds, dtype=torch.long)
        counter = torch.zeros(b, dtype=torch.long)
        common = dict(
            obs=torch.zeros(b, cfg.obs_horizon, cfg.frame_dim, device=self.device),
            has_obs=torch.zeros(b, dtype=torch.bool, device=self.device),
            steps=torch.zeros(b, dtype=torch.long, device=self.device),
        )
        kind = self._kind_fields(b, seed, counter)
        return self.state_cls(seed=seed, counter=counter, **common, **kind)

    def zero_obs(self, batch: int) -> Obs:
        """A placeholder observation for ``batch`` sessions (warm-up forwards)."""
        state = torch.zeros(batch, self.cfg.obs_dim)
        if not self.cfg.is_visual:
            return state
        dtypes = {"rgb": torch.uint8, "depth": torch.int32}  # torch has no uint16: depth travels as int32
        return {"state": state, **{k: torch.zeros(batch, *shp, dtype=dtypes["depth" if k.endswith("_depth") else "rgb"])
                                   for k, shp in zip(self.cfg.image_keys, self.cfg.image_shapes)}}

    def _frame(self, obs: Obs, batch: int) -> Tensor:
        """The newest frame's conditioning ``(B, 1, frame_dim)``: the normalised state, then
        (visual policies) every camera's features."""
        images = None
        if isinstance(obs, Mapping):
            images = {k: v for k, v in obs.items() if k != "state"}
            obs = obs["state"]
        if obs.shape != (batch, self.cfg.obs_dim):
            raise ValueError(f"obs must have shape {(batch, self.cfg.obs_dim)}, got {tuple(obs.shape)}")
        if obs.dtype != torch.float32 or obs.device != self.device:
            obs = obs.to(self.device, torch.float32)
        o = self.obs_normalizer.normalize(obs)
        if self.cfg.is_visual:
            want = dict(zip(self.cfg.image_keys, self.cfg.image_shapes))
            if images is None or set(images) != set(want):
                raise ValueError(f"obs needs images {sorted(want)}, got {sorted(images or {})}")
            for k, shp in want.items():
                if tuple(images[k].shape) != (batch, *shp):
                    raise ValueError(f"obs[{k!r}] must have shape {(batch, *shp)}, got {tuple(images[k].shape)}")
            enc = self.model.obs_encoder
            feats = enc({k: v.to(self.device) for k, v in images.items()})
            o = torch.cat([o, feats.to(o.dtype)], dim=-1)
        return o[:, None]

    def observe(self, state: S, obs: Obs) -> None:
        """Push the newest raw observation ``(B, C_o)`` (a visual policy's: a map with
        ``"state"`` and one ``(B, H, W, C)`` frame per camera, encoded here); the first one
        fills the whole window."""
        o = self._frame(obs, state.batch_size)  # (B, 1, frame_dim)
        if state.obs.shape[1] == 1:
            state.obs = o
        else:  # a session's first observation fills its whole window (where broadcasts o)
            shifted = torch.cat([state.obs[:, 1:], o], dim=1)
            state.obs = torch.where(state.has_obs[:, None, None], shifted, o)
        state.has_obs = torch.ones_like(state.has_obs)

    def pop_action(self, state: S) -> Tensor:
        """The action to execute now, ``(B, C_a)`` in the raw action space."""
        if self.needs_forward(state).any():
            raise RuntimeError("pop_action called on a session that still needs a forward")
        a = self._take_action(state)
        state.steps = state.steps + 1
        return self.action_normalizer.unnormalize(a)

    hashed_noise: bool | None = None  # None: the hashed device streams on CUDA, the CPU generator elsewhere

    @property
    def noise_on_device(self) -> bool:
        """Whether noise comes from the hashed streams drawn where the policy runs
        (:func:`rnrdp.noise.draw_hashed`; the default on CUDA) rather than the CPU generator
        streams (:func:`rnrdp.noise.draw`; the default on CPU, every shipped action stream).
        A CPU policy with ``hashed_noise = True`` is the CPU reference of a CUDA one."""
        return self.device.type == "cuda" if self.hashed_noise is None else bool(self.hashed_noise)

    def _draw(self, seeds: Tensor, counters: Tensor, shape: tuple[int, ...]) -> Tensor:
        """``(B, *shape)`` normals on the policy's device from the sessions' streams (counters
        not advanced)."""
        if self.noise_on_device:
            return noise.draw_hashed(seeds.to(self.device), counters.to(self.device), shape)
        return noise.draw(seeds, counters, shape).to(self.device)

    def _noise(self, state: S, shape: tuple[int, ...], rows: Tensor | None = None) -> Tensor:
        """Draw ``(B, *shape)`` from each session's own stream and advance its counter; with
        ``rows`` (bool ``(B,)``) only those sessions draw, the others get zeros."""
        if self.noise_on_device:  # stateless hashes: drawing every row and masking is the same
            out = self._draw(state.seed, state.counter, shape)
            if rows is not None:
                out = out * rows.to(self.device).view(-1, *([1] * len(shape)))
            state.counter = state.counter + (1 if rows is None else rows.cpu().long())
            return out
        if rows is None:
            out = noise.draw(state.seed, state.counter, shape)
            state.counter = state.counter + 1
            return out.to(self.device)
        rows = rows.cpu()
        out = torch.zeros((state.batch_size, *shape))
        out[rows] = noise.draw(state.seed[rows], state.counter[rows], shape)
        state.counter = state.counter + rows.long()
        return out.to(self.device)

    def _obs_cond(self, state: S) -> Tensor:
        """``(B, T_o * frame_dim)`` (``frame_dim = C_o`` for a state policy)."""
        return state.obs.flatten(1)

    @torch.no_grad()
    def act(self, state: S, obs: Obs) -> tuple[Tensor, Tensor]:
        """Observe and return ``(actions (B, C_a), nfe (B,))``; sessions needing fewer forwards
        are dropped from later forwards, exactly as a batching server does."""
        self.observe(state, obs)
        nfe = torch.zeros(state.batch_size, dtype=torch.long)
        while True:  # while every row needs a forward (always so at B = 1): no split and re-stack
            need = self.needs_forward(state)
            if not bool(need.all()):
                break
            self.forward(state)
            nfe += 1
        if not bool(need.any()):
            return self.pop_action(state), nfe
        parts = state.split()
        while True:
            todo = [i for i, p in enumerate(parts) if bool(self.needs_forward(p))]
            if not todo:
                break
            sub = self.state_cls.stack([parts[i] for i in todo])
            self.forward(sub)
            for i, p in zip(todo, sub.split()):
                parts[i] = p
                nfe[i] += 1
        merged = self.state_cls.stack(parts)
        actions = self.pop_action(merged)
        state.__dict__.update(merged.__dict__)
        return actions, nfe

    def reset(self, state: S, seeds: list[int] | None = None) -> S:
        """A fresh state for the same sessions (same seeds unless new ones are given)."""
        return self.new_state(state.seed.tolist() if seeds is None else seeds)

    def obs_spec(self) -> dict[str, dict]:
        """Every observation key with its per-frame shape and wire dtype."""
        c = self.cfg
        spec = {"state": {"shape": [c.obs_dim], "dtype": "float32"}}
        for k, shp in zip(c.image_keys, c.image_shapes):
            spec[k] = {"shape": list(shp), "dtype": "uint16" if k.endswith("_depth") else "uint8"}
        return spec

    def describe(self) -> str:
        """One line for ``/models``: what the model is and what its actions cost."""
        return f"{self.kind} policy, {self.nfe_per_action():.3g} NFE per action"

    def metadata(self) -> dict:
        c = self.cfg
        return {
            "kind": c.kind,
            "description": self.describe(),
            "task": c.task,
            "env_id": c.env_id,
            "control_mode": c.control_mode,
            "obs_dim": c.obs_dim,
            "action_dim": c.action_dim,
            "obs_horizon": c.obs_horizon,
            "obs_spec": self.obs_spec(),
            "buffer_size": c.buffer_size if c.kind == "rnrdp" else None,
            "pred_horizon": c.pred_horizon if c.kind != "rnrdp" else None,
            "action_horizon": c.action_horizon if c.kind != "rnrdp" else 1,
            "nfe_per_action": self.nfe_per_action(),
            "max_episode_steps": c.max_episode_steps,
            "control_hz": c.control_hz,
            "execution": self.execution,
        }
