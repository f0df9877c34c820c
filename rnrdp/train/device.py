"""Where and in what precision a training run computes: the device, DDP ranks, bf16."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist

from rnrdp.train.errors import TrainError


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(device: str, info: DistInfo) -> torch.device:
    """``device`` is ``cpu`` or ``cuda`` (``auto`` already resolved)."""
    if device == "cuda":
        if not torch.cuda.is_available():
            raise TrainError("--device cuda requested but CUDA is not available")
        torch.cuda.set_device(info.local_rank)
        return torch.device("cuda", info.local_rank)
    return torch.device(device)


def cpu_bf16_flags(cpuinfo: str | None = None) -> list[str]:
    """The bf16 matrix units this CPU advertises in ``/proc/cpuinfo`` (``amx_bf16``,
    ``avx512_bf16``); empty where there are none or the file cannot be read (not Linux)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return []
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags = set(line.partition(":")[2].split())
            return [f for f in ("amx_bf16", "avx512_bf16") if f in flags]
    return []


def resolve_precision(precision: str, dev: torch.device, cpuinfo: str | None = None) -> tuple[str, str]:
    """``auto|fp32|bf16`` -> ``(fp32|bf16, why)``.

    auto picks bf16 where the hardware has bf16 matrix units: a CPU with AMX-BF16 or
    AVX512-BF16 (without them bf16 matmuls are converted in software and are no faster than
    fp32) and a GPU that supports bf16.  At paper size (f = 84, UNet 64-128-256, batch 256)
    bench/bench_train_step.py measures the gain; very small models (16-32-64) gain nothing.
    """
    if precision in ("fp32", "bf16"):
        return precision, "requested"
    if precision != "auto":
        raise TrainError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    if dev.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return ("bf16", "auto: the GPU supports bf16") if ok else ("fp32", "auto: the GPU has no bf16")
    if dev.type == "cpu":
        flags = cpu_bf16_flags(cpuinfo)
        if flags:
            return "bf16", f"auto: the CPU has {', '.join(f.upper().replace('_', '-') for f in flags)}"
        return "fp32", "auto: the CPU has no AMX-BF16 or AVX512-BF16"
    return "fp32", f"auto: no bf16 policy for device type {dev.type!r}"
