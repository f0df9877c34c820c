"""Random-weight checkpoints for the sim-client tests (run as a subprocess: it imports torch).

    python make_ckpts.py OUT_DIR NAME=TASK:KIND[:obs_dim:action_dim[:size]] ...

``size`` is ``tiny`` (down dims 16-32-64, f=8; the default) or ``paper`` (64-128-256 and the
task's own f).  The normalisers span [-1, 1], the env's action range.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from rnrdp.checkpoint import Checkpoint, save_checkpoint
from rnrdp.config import PolicyConfig
from rnrdp.normalizer import MinMaxNormalizer
from rnrdp.policy import build_model


def make(out: Path, name: str, spec: str) -> Path:
    parts = spec.split(":")
    task, kind = parts[0], parts[1]
    obs_dim = int(parts[2]) if len(parts) > 2 and parts[2] else None
    act_dim = int(parts[3]) if len(parts) > 3 and parts[3] else None
    size = parts[4] if len(parts) > 4 else "tiny"
    if size == "paper":
        over = {}
    else:
        over = dict(down_dims=(16, 32, 64), step_embed_dim=16, buffer_size=8)
    cfg = PolicyConfig.for_task(task, kind, obs_dim=obs_dim, action_dim=act_dim, **over)
    torch.manual_seed(0)
    model = build_model(cfg)
    ones_o, ones_a = torch.ones(cfg.obs_dim), torch.ones(cfg.action_dim)
    ck = Checkpoint(
        config=cfg,
        weights=model.state_dict(),
        obs_normalizer=MinMaxNormalizer(-ones_o, ones_o),
        action_normalizer=MinMaxNormalizer(-ones_a, ones_a),
        provenance={"note": "random weights for rnrdp_sim tests", "size": size},
    )
    path = out / f"{name}.pt"
    save_checkpoint(path, ck)
    return path


def main(argv: list[str]) -> None:
    out = Path(argv[0])
    out.mkdir(parents=True, exist_ok=True)
    for item in argv[1:]:
        name, spec = item.split("=", 1)
        print(make(out, name, spec))


if __name__ == "__main__":
    main(sys.argv[1:])
