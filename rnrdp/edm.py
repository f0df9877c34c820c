"""DP-EDM: Diffusion Policy trained and sampled in the EDM formulation (Karras et al., NeurIPS
2022, "Elucidating the Design Space of Diffusion-Based Generative Models").

It plans and executes chunks exactly as :class:`rnrdp.dp.DiffusionPolicy` does (same
network, same ``T_p`` / ``T_a`` windows, same queue: the actions ``[T_o - 1, T_o - 1 + T_a)``
of a finished chunk are executed, one per act); the noise, the network's parametrisation and
the sampler are EDM's.

Noise: ``x = a + sigma n`` with ``a`` the normalised clean chunk ``(B, T_p, C_a)`` (actions in
``[-1, 1]``, so ``sigma_data = 0.5``) and ``n`` standard normal.  The denoiser is the
network ``F`` preconditioned as in the paper's Table 1::

    D(x; sigma) = c_skip x + c_out F(c_in x; c_noise)
    c_skip = sd^2 / (sigma^2 + sd^2)       c_out = sigma sd / sqrt(sigma^2 + sd^2)
    c_in = 1 / sqrt(sigma^2 + sd^2)        c_noise = ln(sigma) / 4

Training (:func:`rnrdp.train.loop.diffusion_loss`, kind ``edm``) draws one
``ln(sigma) ~ N(P_mean = -1.2, P_std = 1.2)`` per chunk and minimises
``lambda(sigma) ||D(x; sigma) - a||^2`` with ``lambda = (sigma^2 + sd^2) / (sigma sd)^2``,
computed as the equal ``||F - (a - c_skip x) / c_out||^2`` (:func:`f_target`).

Sampling (``heunN``, default ``heun80``): ``N`` deterministic Heun steps (the paper's
Algorithm 1 with ``S_churn = 0``) on the probability-flow ODE ``dx/dsigma = (x - D(x; sigma)) /
sigma`` over :func:`heun_sigmas` (``sigma_max = 80`` to ``sigma_min = 0.002`` with ``rho = 7``,
then 0).  A chunk starts as fresh unit noise from the session's own stream, drawn exactly
where Diffusion Policy draws its (so a session is a pure function of its seed and
observations, alone or batched), and every denoiser output is clipped to ``[-1, 1]``: the
sampling of the EDM teacher of Consistency Policy (Prasad et al. 2024), which is the RNR-DP
paper's DP-EDM (see "Start and clip" below); each step is an Euler NFE then, except into
``sigma_N = 0``, a correction NFE: ``2N - 1`` NFEs per chunk, one per :meth:`forward`.
Between the two NFEs of a step the session keeps the Euler slope in
:attr:`EDMState.deriv`, so rows of one batch may be at any NFE of their chunks.

Start and clip.  EDM's Algorithm 1 starts at ``sigma_max z`` and never clips.  Consistency
Policy's teacher, the model the RNR-DP paper evaluates as DP-EDM, starts the same chain from
``z`` itself (a smaller initial variance, by its code) and clamps each denoiser output to
the action range.  On a Relocate network at UNet 32-64-128 (``python bench/edm_start.py``)
Algorithm 1 as written gives chunks 23 times further from the demos' (mean squared error
0.038 against 0.0016): 40% success against the reference's 76%
(``docs/results/2026-12-24-edm.md``).  That network's denoiser is least accurate at
``sigma`` 0.3-1, and a chain that carries real noise through those levels keeps their
error, where a chain started small reaches them with ``x`` already close to ``D(x)``.  The
shipped network (UNet 64-128-256) is accurate there, and the two chains differ by 2 times.
:attr:`EDMPolicy.start_scale` and :attr:`EDMPolicy.clip_denoiser` select Algorithm 1 as
written (``80.0``, ``False``).

Deviations from the EDM paper:

* The network is this project's 1-D conditional UNet (:mod:`rnrdp.model`), not DDPM++ /
  NCSN++, and its level embedding is the sinusoidal one of Diffusion Policy: ``c_noise`` goes
  in as the level ``LEVEL_SCALE * c_noise = 25 ln(sigma)`` (:func:`network_levels`), so the
  range sampled, about ``[-155, 110]``, spans the embedding's frequencies as DP's integer
  levels ``0..99`` do (raw ``c_noise``, within ``[-1.6, 1.1]``, would leave all but its fastest
  frequencies flat).  A constant factor on ``c_noise`` is a reparametrisation of the same
  conditioning, not a change of the method.
* No stochastic churn (``S_churn = 0``), as asked of the baseline: the sampler is
  deterministic given the initial noise.  ``N = 1`` (not defined in the paper) is one Euler
  step from ``sigma_max`` to 0, i.e. the denoiser's output at ``sigma_max``: 1 NFE.
* The finished chunk is clipped to ``[-1, 1]`` (the normalised action range) before it is
  executed, as Diffusion Policy's sampler clips its clean estimate; the ODE itself is not
  clipped.
* No EMA-length or learning-rate choices of the paper: training uses this project's loop
  (AdamW, warm-up + cosine, EMA) and a policy config's ``prediction_type`` is unused (kept
  at its default: ``F``'s target is fixed by the preconditioning).
* ``sigma_data = 0.5``, the paper's value for data in ``[-1, 1]``, is taken as given, not
  measured on the demos (min-max normalised actions fill ``[-1, 1]`` but are not uniform on it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rnrdp.dp import DiffusionPolicy
from rnrdp.policy import Policy, StepStatus
from rnrdp.state import ChunkState

SAMPLERS = ("heun",)
DEFAULT_STEPS = 80  # the RNR-DP paper's EDM row: 80 steps
SIGMA_DATA = 0.5
P_MEAN, P_STD = -1.2, 1.2  # training: ln(sigma) ~ N(P_MEAN, P_STD^2)
SIGMA_MIN, SIGMA_MAX, RHO = 0.002, 80.0, 7.0
LEVEL_SCALE = 100.0  # the network's level = LEVEL_SCALE * c_noise = 25 ln(sigma)


def precondition(sigma: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(c_skip, c_out, c_in, c_noise)``, each shaped like ``sigma`` (any shape, > 0)."""
    sd2 = SIGMA_DATA**2
    s2 = sigma**2
    c_skip = sd2 / (s2 + sd2)
    c_out = sigma * SIGMA_DATA / (s2 + sd2).sqrt()
    c_in = 1 / (s2 + sd2).sqrt()
    c_noise = sigma.log() / 4
    return c_skip, c_out, c_in, c_noise


def consistency_precondition(sigma: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """A consistency model's ``(c_skip, c_out, c_in, c_noise)`` (Song et al. 2023, App. C):
    EDM's, with ``sigma - SIGMA_MIN`` in ``c_skip`` and ``c_out`` so that at ``SIGMA_MIN``
    ``c_skip = 1`` and ``c_out = 0``: the student's ``f(x; SIGMA_MIN) = x``, the boundary that
    ties its chain to the data.  Each shaped like ``sigma`` (any shape, ``>= SIGMA_MIN``)."""
    sd2 = SIGMA_DATA**2
    shifted = sigma - SIGMA_MIN
    c_skip = sd2 / (shifted**2 + sd2)
    c_out = shifted * SIGMA_DATA / (sigma**2 + sd2).sqrt()
    c_in = 1 / (sigma**2 + sd2).sqrt()
    return c_skip, c_out, c_in, sigma.log() / 4


def denoiser(net, x: Tensor, sigma: Tensor, cond: Tensor, clip: bool = True, consistency: bool = False) -> Tensor:
    """``D(x; sigma)`` of a network ``net(x, levels, cond)``: ``x (B, L, C_a)``, ``sigma (B,)``
    ``> 0``, ``cond (B, C_cond)`` -> ``(B, L, C_a)`` fp32, clipped to ``[-1, 1]`` if ``clip``.
    ``consistency``: a consistency student's ``f(x; sigma)`` (:func:`consistency_precondition`)
    instead of EDM's denoiser."""
    pre = consistency_precondition if consistency else precondition
    c_skip, c_out, c_in, c_noise = (v[:, None, None] for v in pre(sigma))
    levels = network_levels(c_noise[:, 0, 0])[:, None].expand(-1, x.shape[1])
    den = c_skip * x + c_out * net(c_in * x, levels, cond).float()
    return den.clamp(-1.0, 1.0) if clip else den


def heun_step(denoise, x: Tensor, sigma: Tensor, sigma_next: Tensor) -> Tensor:
    """One Heun step of the probability-flow ODE from ``sigma`` to ``sigma_next`` (both
    ``(B,)``, ``sigma_next > 0``): ``x (B, L, C_a)`` -> ``(B, L, C_a)``, two calls of
    ``denoise(x, sigma)``; the same arithmetic as :meth:`EDMPolicy._denoise_step`'s two NFEs."""
    s, s_next = sigma[:, None, None], sigma_next[:, None, None]
    d = (x - denoise(x, sigma)) / s
    x_euler = x + (s_next - s) * d
    d_next = (x_euler - denoise(x_euler, sigma_next)) / s_next
    return x + (s_next - s) * (d + d_next) / 2


def loss_weight(sigma: Tensor) -> Tensor:
    """EDM's ``lambda(sigma) = (sigma^2 + sd^2) / (sigma sd)^2``, shaped like ``sigma``
    (``= 1 / c_out^2``: the weight that gives ``F`` a unit-weighted loss)."""
    return (sigma**2 + SIGMA_DATA**2) / (sigma * SIGMA_DATA) ** 2


def network_levels(c_noise: Tensor) -> Tensor:
    """The float levels the UNet's sinusoidal embedding gets for ``c_noise`` (same shape)."""
    return LEVEL_SCALE * c_noise


def train_sigmas(batch: int, generator: torch.Generator | None = None) -> Tensor:
    """``(batch,)`` training noise levels, ``ln(sigma) ~ N(P_MEAN, P_STD^2)``, one per chunk."""
    return (P_MEAN + P_STD * torch.randn(batch, generator=generator)).exp()


def f_target(actions: Tensor, noisy: Tensor, sigma: Tensor) -> Tensor:
    """What ``F`` learns at ``noisy = actions + sigma n`` (``(B, L, C_a)``, ``sigma (B,)``):
    ``(a - c_skip x) / c_out``.  ``||F - f_target||^2 = lambda ||D - a||^2`` exactly."""
    c_skip, c_out, _, _ = precondition(sigma)
    return (actions - c_skip[:, None, None] * noisy) / c_out[:, None, None]


def heun_sigmas(steps: int) -> Tensor:
    """``(steps + 1,)`` float32 descending levels of an ``steps``-step Heun chain:
    ``sigma_i = (smax^(1/rho) + i / (N - 1) (smin^(1/rho) - smax^(1/rho)))^rho`` for
    ``i < N`` (80 first, 0.002 last), then ``sigma_N = 0``.  ``N = 1``: ``[80, 0]``."""
    if not isinstance(steps, int) or steps < 1:
        raise ValueError(f"a Heun chain takes at least 1 step, got {steps!r}")
    if steps == 1:
        return torch.tensor([SIGMA_MAX, 0.0])
    hi, lo = SIGMA_MAX ** (1 / RHO), SIGMA_MIN ** (1 / RHO)
    grid = [(hi + i / (steps - 1) * (lo - hi)) ** RHO for i in range(steps)]
    grid[0], grid[-1] = SIGMA_MAX, SIGMA_MIN  # exact ends (the power rounds them in the last digits)
    return torch.tensor(grid + [0.0], dtype=torch.float64).float()


@dataclass
class EDMState(ChunkState):
    """:class:`ChunkState` plus the slope between a Heun step's two NFEs (``B`` rows)."""

    deriv: Tensor  # (B, T_p, C_a): d_i = (x_i - D(x_i; sigma_i)) / sigma_i of the current step's Euler NFE


class EDMPolicy(DiffusionPolicy):
    """DP-EDM behind Diffusion Policy's chunk planning; ``num_inference_steps`` is the number
    ``N`` of Heun steps (``2N - 1`` NFEs a chunk, :attr:`nfe_per_chunk`)."""

    state_cls = EDMState
    start_scale: float = 1.0  # a chunk starts as start_scale * z at sigma_max (Algorithm 1: SIGMA_MAX)
    clip_denoiser: bool = True  # clip every D(x; sigma) to [-1, 1] (Algorithm 1: no clipping)

    def __init__(self, *args, sampler: str = "heun", num_inference_steps: int | None = None, **kwargs):
        Policy.__init__(self, *args, **kwargs)  # DiffusionPolicy's own samplers do not apply
        if self.cfg.kind != "edm":
            raise ValueError(f"EDMPolicy needs an edm config, got kind={self.cfg.kind!r}")
        if sampler not in SAMPLERS:
            raise ValueError(f"DP-EDM samples with Heun's method ('heun', served as heunN), got sampler={sampler!r}")
        n = DEFAULT_STEPS if num_inference_steps is None else num_inference_steps
        sig = heun_sigmas(n)
        self.sampler = "heun"
        self.num_inference_steps = n
        self.nfe_per_chunk = 2 * n - 1
        self.sigmas = sig.to(self.device)  # (N + 1,)
        self.timesteps = None  # DDPM levels: none here
        self.stride = 0

    def _kind_fields(self, batch: int, seed: Tensor, counter: Tensor) -> dict[str, Tensor]:
        fields = super()._kind_fields(batch, seed, counter)
        fields["deriv"] = torch.zeros_like(fields["chunk"])
        return fields

    def nfe_per_action(self) -> float:
        return self.nfe_per_chunk / self.cfg.action_horizon

    @property
    def first_act_nfe(self) -> int:
        return self.nfe_per_chunk

    def describe(self) -> str:
        c, n = self.cfg, self.num_inference_steps
        return (f"DP-EDM (Karras et al. 2022), Heun-{n}: {self.nfe_per_chunk} NFE per chunk of T_p = {c.pred_horizon}, "
                f"executes T_a = {c.action_horizon} of it ({self.nfe_per_action():.3g} NFE per action)")

    def step_status(self, state: EDMState) -> StepStatus:
        nf = self.needs_forward(state).tolist()
        n = self.nfe_per_chunk
        return StepStatus(nf, [False] * len(nf), [max(1, n - k) for k in state.k.tolist()])

    def denoise(self, state: EDMState, x: Tensor, sigma: Tensor) -> Tensor:
        """``D(x; sigma)`` for every row: ``x (B, T_p, C_a)``, ``sigma (B,)`` > 0 -> ``(B, T_p, C_a)``,
        conditioned on the rows' observation windows."""
        return denoiser(self.net, x, sigma, self._obs_cond(state), clip=self.clip_denoiser)

    def _denoise_step(self, state: EDMState) -> Tensor:
        """One NFE on every row's chunk.  NFE ``k`` of a chunk is Heun step ``i = k // 2``'s
        Euler NFE (``k`` even: from ``sigma_i``, slope kept in ``deriv``) or its correction
        (``k`` odd: at ``sigma_{i+1}``, averaging the two slopes).  ``(B,)`` bool: the chunks
        now finished (clipped to ``[-1, 1]``; their ``k`` not reset)."""
        starting = state.k == 0
        self._start_chunks(state)  # unit noise for the starters, drawn as DP draws it
        x = torch.where(starting[:, None, None], state.chunk * self.start_scale, state.chunk)
        k = state.k
        euler = (k % 2 == 0)[:, None, None]
        step = k // 2
        t_cur, t_next = self.sigmas[step], self.sigmas[step + 1]  # (B,)
        t_eval = torch.where(k % 2 == 0, t_cur, t_next)
        den = self.denoise(state, x, t_eval)
        d = (x - den) / t_eval[:, None, None]
        h = (t_next - t_cur)[:, None, None]
        # Euler: x + h d (into sigma = 0 that is D itself); correction: x is the Euler point
        # x_i + h d_i, and x_{i+1} = x_i + h (d_i + d') / 2 = x + h (d' - d_i) / 2
        x_euler = torch.where((t_next == 0)[:, None, None], den, x + h * d)
        x_corr = x + h * (d - state.deriv) / 2
        chunk = torch.where(euler, x_euler, x_corr)
        state.deriv = torch.where(euler, d, state.deriv)
        state.k = k + 1
        done = state.k == self.nfe_per_chunk
        state.chunk = torch.where(done[:, None, None], chunk.clamp(-1.0, 1.0), chunk)
        return done

    def metadata(self) -> dict:
        m = super().metadata()
        m.update(nfe_per_chunk=self.nfe_per_chunk, sigma_max=SIGMA_MAX, sigma_min=SIGMA_MIN, rho=RHO)
        return m

