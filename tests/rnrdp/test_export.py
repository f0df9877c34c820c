"""``rnrdp-export OLD.pt OUT/``: the folder it writes acts exactly like the file (issue 29)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch

from rnrdp.checkpoint import build_policy, load_checkpoint, save_checkpoint
from rnrdp.export import main
from rnrdp_server.testing import make_checkpoint

ROOT = Path(__file__).resolve().parents[2]


def _lockstep(a, b, obs_dim: int, steps: int, seed: int = 11) -> int:
    """Both act on the same observations from the same session seed; the actions compared."""
    g = torch.Generator().manual_seed(seed)
    sa, sb = a.new_state(seed), b.new_state(seed)
    with torch.no_grad():
        for _ in range(steps):
            obs = torch.randn(1, obs_dim, generator=g)
            xa, xb = a.act(sa, obs)[0], b.act(sb, obs)[0]
            assert torch.equal(xa, xb), (xa - xb).abs().max()
    return steps


def _export(capsys, src, out, *extra) -> str:
    assert main([str(src), str(out), *extra]) == 0
    line = capsys.readouterr().out.strip()
    assert "\n" not in line
    return line


def _one_line_error(capsys, argv) -> str:
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-export: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


@pytest.mark.parametrize("kind, kw", [("rnrdp", {}), ("dp", {"sampler": "ddim", "num_inference_steps": 3})])
def test_an_exported_tiny_checkpoint_gives_bit_identical_actions(tmp_path, capsys, kind, kw):
    src = make_checkpoint(tmp_path / "tiny.pt", kind, seed=3)
    out = tmp_path / "tiny"
    line = _export(capsys, src, out)
    digest = hashlib.sha256((out / "model.safetensors").read_bytes()).hexdigest()
    assert line.startswith(f"rnrdp-export: wrote {out}/ (model.safetensors: ") and f"sha256 {digest}" in line
    assert line.endswith(f"from {src}, read back identical")
    old, new = load_checkpoint(src), load_checkpoint(out)
    _lockstep(build_policy(old, compile=False, **kw), build_policy(new, compile=False, **kw), old.config.obs_dim, 6)


def test_a_shipped_checkpoint_exports_to_the_same_actions(tmp_path, capsys):
    shipped = ROOT / "checkpoints" / "relocate-rnrdp"
    src = tmp_path / "relocate-rnrdp.pt"  # the shipped checkpoint in the .pt form it had before it moved to a folder
    save_checkpoint(src, load_checkpoint(shipped))
    out = tmp_path / "relocate-rnrdp"
    _export(capsys, src, out)
    assert (out / "model.safetensors").read_bytes() == (shipped / "model.safetensors").read_bytes()
    old, new = load_checkpoint(src), load_checkpoint(out)
    assert new.provenance == old.provenance and new.config == old.config
    _lockstep(build_policy(old, compile=False), build_policy(new, compile=False), 39, 4)


def test_an_existing_out_is_refused_unless_forced(tmp_path, capsys):
    src = make_checkpoint(tmp_path / "a.pt", "rnrdp", seed=0)
    other = make_checkpoint(tmp_path / "b.pt", "dp", seed=1)
    out = tmp_path / "out"
    _export(capsys, src, out)
    err = _one_line_error(capsys, [other, out])
    assert err == f"rnrdp-export: error: {out}: exists and is not empty; pass --force to replace a checkpoint folder there"
    assert load_checkpoint(out).config.kind == "rnrdp"
    _export(capsys, other, out, "--force")
    assert load_checkpoint(out).config.kind == "dp"
    (tmp_path / "empty").mkdir()
    _export(capsys, src, tmp_path / "empty")  # an empty folder is no one's work
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    err = _one_line_error(capsys, [src, mine, "--force"])
    assert "holds files other than a checkpoint's (notes.txt); not replacing it" in err
    assert (mine / "notes.txt").read_text() == "keep" and not (mine / "model.safetensors").exists()


def test_bad_arguments_are_one_line(tmp_path, capsys):
    src = make_checkpoint(tmp_path / "a.pt", "rnrdp", seed=0)
    assert "no such checkpoint file or folder" in _one_line_error(capsys, [tmp_path / "nope.pt", tmp_path / "o"])
    (tmp_path / "junk.pt").write_bytes(b"\x00junk" * 50)
    assert "junk.pt: not a readable rnrdp checkpoint" in _one_line_error(capsys, [tmp_path / "junk.pt", tmp_path / "o"])
    assert "a name ending in .pt is the old file form" in _one_line_error(capsys, [src, tmp_path / "o.pt"])
    (tmp_path / "f").write_text("x")
    assert "f: exists and is a file" in _one_line_error(capsys, [src, tmp_path / "f"])
    _export(capsys, src, tmp_path / "folder")
    assert "is already a checkpoint folder" in _one_line_error(capsys, [tmp_path / "folder", tmp_path / "o"])
    with pytest.raises(SystemExit) as e:
        main([str(src)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rnrdp-export: error: ") and "\n" not in err
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.pt").exists()
