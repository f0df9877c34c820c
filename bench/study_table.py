"""Prints the ablation / study table from in-process evaluations, and plots it.

    .venv/bin/python bench/study_table.py runs/study/ablate [--png docs/ablations.png]

One row per ``NAME.json`` (written by ``rnrdp-client --ckpt ... --json``) in the folder, with
what its checkpoint ``NAME.pt`` records (a ``NAME-<suffix>.json`` without its own checkpoint,
e.g. ``f56-noise-init.json``, reads ``NAME.pt``): f, prediction type, noise-level schedule,
iterations, final loss, the buffer-use ratio (how much the executed action moves when the relay
buffer is swapped, relative to swapping the observations), success with its 95% Wilson
interval and the mean return.  The PNG shows success with its interval, one bar per row.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _ckpt_for(folder: Path, name: str) -> Path | None:
    while name:
        p = folder / f"{name}.pt"
        if p.is_file():
            return p
        name = name.rpartition("-")[0]
    return None


def rows(folder: Path) -> list[dict]:
    from rnrdp.checkpoint import load_checkpoint

    out = []
    for js in sorted(folder.glob("*.json")):
        r = json.loads(js.read_text())
        if "successes" not in r:
            continue
        ck = _ckpt_for(folder, js.stem)
        c = load_checkpoint(ck) if ck is not None else None
        prov = c.provenance if c is not None else {}
        tc = prov.get("train_config", {}) or {}
        bu = prov.get("buffer_use") or {}
        cfg = c.config if c is not None else None
        out.append({
            "name": js.stem,
            "kind": cfg.kind if cfg else "?",
            "f": (cfg.buffer_size if cfg.kind == "rnrdp" else cfg.pred_horizon) if cfg else None,
            "prediction": cfg.prediction_type if cfg else "?",
            "schedule": tc.get("schedule", "?") if (cfg and cfg.kind == "rnrdp") else "-",
            "iterations": prov.get("iterations"),
            "final_loss": prov.get("final_loss"),
            "buffer_ratio": bu.get("ratio"),
            "model": r["model"],
            "success_rate": r["success_rate"],
            "success_ci95": r["success_ci95"],
            "successes": r["successes"],
            "episodes": r["episodes"],
            "return_mean": r["return_mean"],
        })
    return out


def _f(v, spec):
    return "-" if v is None else format(v, spec)


def table(rs: list[dict]) -> str:
    head = ["variant", "kind", "f / T_p", "prediction", "schedule", "iterations", "final loss", "buffer use",
            "success (95% CI)", "return"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rs:
        lo, hi = r["success_ci95"]
        lines.append("| " + " | ".join([
            r["name"], r["kind"], _f(r["f"], "d"), r["prediction"], r["schedule"], _f(r["iterations"], "d"),
            _f(r["final_loss"], ".3f"), _f(r["buffer_ratio"], ".2f"),
            f"{r['successes']}/{r['episodes']} = {100 * r['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]",
            _f(r["return_mean"], ".0f"),
        ]) + " |")
    return "\n".join(lines)


def plot(rs: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7, 0.4 * len(rs) + 1.2), dpi=110)
    y = np.arange(len(rs))[::-1]
    sr = np.array([r["success_rate"] for r in rs]) * 100
    lo = np.array([r["success_ci95"][0] for r in rs]) * 100
    hi = np.array([r["success_ci95"][1] for r in rs]) * 100
    ax.barh(y, sr, xerr=np.clip([sr - lo, hi - sr], 0, None), color="tab:green", alpha=0.8, capsize=3)
    for yy, v, end in zip(y, sr, hi):
        ax.text(min(end + 1.5, 92), yy, f"{v:.0f}%", va="center", fontsize=8)
    ax.set_yticks(y)
    ax.set_yticklabels([r["name"] for r in rs], fontsize=8)
    ax.set_xlim(0, 100)
    ax.set_xlabel("success rate (%), 95% Wilson CI")
    ax.grid(axis="x", alpha=0.3)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder")
    ap.add_argument("--png", default=None, help="plot path (default FOLDER/study.png)")
    ap.add_argument("--title", default="Relocate ablations (in-process, lock-step)")
    args = ap.parse_args(argv)
    folder = Path(args.folder)
    rs = rows(folder)
    if not rs:
        raise SystemExit(f"no evaluation JSON (rnrdp-client --ckpt ... --json) in {folder}")
    print(table(rs))
    png = Path(args.png) if args.png else folder / "study.png"
    plot(rs, png, args.title)
    print(f"plot: {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
