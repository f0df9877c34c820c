"""``rnrdp-export OLD.pt OUT/``: an old ``.pt`` checkpoint as a checkpoint folder.

The folder (``model.safetensors``, ``config.json``, ``provenance.json``; see
:mod:`rnrdp.checkpoint`) is read back and compared with the file before the command reports
success: the same tensors bit for bit, the same config, stats and provenance, so it gives the
same actions.  ``OUT`` must be absent or empty; ``--force`` replaces an earlier checkpoint
folder there (never a folder holding other files).  Errors are one line, exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NoReturn

import torch

from rnrdp.checkpoint import (
    WEIGHTS_FILE, Checkpoint, CheckpointError, load_checkpoint, save_checkpoint_folder,
)

EXIT_ERROR = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not argparse's usage block
        self.exit(EXIT_ERROR, f"{self.prog}: error: {message} (see --help)\n")


def _differences(a: Checkpoint, b: Checkpoint) -> list[str]:
    """What differs between two checkpoints (exact comparison)."""
    out = []
    if a.config != b.config:
        out.append("config")
    if a.provenance != b.provenance:
        out.append("provenance")
    if set(a.weights) != set(b.weights):
        out.append("tensor names")
    else:
        out += [f"tensor {k!r}" for k, v in a.weights.items()
                if v.dtype != b.weights[k].dtype or not torch.equal(v, b.weights[k])][:3]
    for name in ("obs_normalizer", "action_normalizer"):
        x, y = getattr(a, name), getattr(b, name)
        if x.min_range != y.min_range or not (torch.equal(x.low, y.low) and torch.equal(x.high, y.high)):
            out.append(name)
    return out


def export(src: str | Path, out: str | Path, force: bool = False) -> str:
    """Convert ``src`` (a ``.pt`` checkpoint) into the folder ``out``; the line to print.
    CheckpointError for anything that stops it."""
    src, out = Path(src), Path(out)
    if src.is_dir():
        raise CheckpointError(f"{src}: is already a checkpoint folder; rnrdp-export converts a .pt file")
    if out.suffix == ".pt":
        raise CheckpointError(f"{out}: OUT is the folder to write; a name ending in .pt is the old file form")
    if out.exists() and not out.is_dir():
        raise CheckpointError(f"{out}: exists and is a file; OUT must be a new or empty folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise CheckpointError(f"{out}: exists and is not empty; pass --force to replace a checkpoint folder there")
    ckpt = load_checkpoint(src)
    digest = save_checkpoint_folder(out, ckpt)
    back = load_checkpoint(out)
    diff = _differences(ckpt, back)
    if diff:
        raise CheckpointError(f"{out}: read back differs from {src} in {', '.join(diff)}")
    size = (out / WEIGHTS_FILE).stat().st_size
    return (f"rnrdp-export: wrote {out}/ ({WEIGHTS_FILE}: {len(back.weights)} tensors, {size / 1e6:.1f} MB, "
            f"sha256 {digest}; config.json; provenance.json) from {src}, read back identical")


def main(argv: list[str] | None = None) -> int:
    p = _Parser(prog="rnrdp-export", description="Convert a .pt checkpoint to a checkpoint folder "
                "(model.safetensors, config.json, provenance.json) that loads without unpickling.")
    p.add_argument("src", metavar="OLD.pt", help="the checkpoint file to convert")
    p.add_argument("out", metavar="OUT", help="the folder to write (absent or empty)")
    p.add_argument("--force", action="store_true", help="replace a checkpoint folder already at OUT")
    args = p.parse_args(argv)
    try:
        line = export(args.src, args.out, force=args.force)
    except (CheckpointError, OSError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        print(f"rnrdp-export: error: {msg}", file=sys.stderr)
        return EXIT_ERROR
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
