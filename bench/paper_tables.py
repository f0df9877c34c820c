"""The paper's tables, row for row, beside what this project measures (``scripts/results.sh``).

    .venv/bin/python bench/paper_tables.py collect runs/results --into docs/paper-tables.json
    .venv/bin/python bench/paper_tables.py render docs/paper-tables.json \\
        --out docs/paper-tables.md --png docs/paper-tables.png

``collect`` folds evaluation files into one small JSON record per cell, keyed
``TASK/METHOD`` (e.g. ``relocate/dp-ddim8``, ``ablate-relocate-4000/linear``), each with its
successes, episodes, the date and the commit it was measured at.  It reads

* ``ROOT/<task>/<method>.json`` -- ``rnrdp-client eval --json`` (in process, lock-step),
  or ``<method>@<seed>.json`` blocks of seeds, summed;
* ``ROOT/served/<task>-<method>-sync/report.json`` -- ``scripts/eval-shipped.sh`` (served,
  lock-step; the ManiSkill2 tasks, whose simulator lives in another venv);
* ``ROOT/ablate/<task>-<iters>/<row>.json`` -- ``scripts/study-ablations.sh``.

A cell measured again replaces the old one, so the file only grows by new cells and is
committed: the page can be rebuilt without re-running hours of evaluation.

``render`` writes the results page: every paper table (success rates, its 1000-episode
means) with our success rate and 95% Wilson interval beside it, and a PNG of the
RNR-DP / DP pairs.  A cell the project cannot fill says why.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

from rnrdp_sim.metrics import wilson_interval

# The paper's success rates (its Tables 1-5, the SDP tables and the appendix schedule table).
# PushChair and TurnFaucet: the "w/ g" columns.  DP is DP-DDPM (100 steps, T_a = 8).
PAPER = {
    "relocate": {"dp-ddpm": .422, "sdp-ddpm": .436, "rnrdp": .585},
    "door": {"dp-ddpm": .558, "rnrdp": .629},
    "pushchair": {"dp-ddpm": .495, "sdp-ddpm": .500, "rnrdp": .547},
    "rollball": {"dp-ddpm": .083, "rnrdp": .121},
    "pusht": {"dp-ddpm": .470, "rnrdp": .491},
    "stackcube-v0": {"dp-ddpm": .960, "dp-ddim1": .000, "dp-ddim2": .214, "dp-ddim4": .959, "dp-ddim8": .964,
                     "edm": .955, "cp-cm1": .214, "cp-cm8": .680, "sdp-ddpm": .961, "rnrdp": .935},
    "turnfaucet": {"dp-ddpm": .495, "dp-ddim1": .000, "dp-ddim2": .433, "dp-ddim4": .482, "dp-ddim8": .477,
                   "edm": .449, "cp-cm1": .051, "cp-cm8": .112, "sdp-ddpm": .480, "rnrdp": .531},
    "pen": {"dp-ddpm": .508, "dp-ddim1": .110, "dp-ddim2": .190, "dp-ddim4": .476, "dp-ddim8": .483,
            "edm": .517, "cp-cm1": .326, "cp-cm8": .483, "rnrdp": .487},
    "hammer": {"dp-ddpm": .120, "dp-ddim1": .000, "dp-ddim2": .000, "dp-ddim4": .000, "dp-ddim8": .000,
               "edm": .120, "cp-cm1": .000, "cp-cm8": .041, "sdp-ddpm": .136, "rnrdp": .139},
    "door-rgb": {"dp-ddpm": .079, "rnrdp": .122},
    "rollball-rgb": {"dp-ddpm": .080, "rnrdp": .131},
    "pusht-rgb": {"dp-ddpm": .349, "rnrdp": .379},
}
# The ablations (RNR-DP; the paper's base is f = 84 with noise prediction).
PAPER_ABLATE = {
    "relocate": {"base": .585, "linear": .323, "random": .389, "p33": .558, "chunkwise": .001,
                 "base-noise-init": .522, "epsilon": .585},
    "door": {"base": .629, "linear": .404, "random": .360, "base-noise-init": .516, "epsilon": .629},
}
PAPER_ACTION_PREDICTION = {"relocate": .154, "door": .374}  # its "Action" row: our base's sample prediction
TASKS = [  # (key, name in the table, group)
    ("relocate", "Relocate", "responsive"), ("door", "Door", "responsive"),
    ("pushchair", "PushChair", "responsive"), ("rollball", "RollBall", "responsive"), ("pusht", "PushT", "responsive"),
    ("stackcube-v0", "StackCube (MS2)", "regular"), ("turnfaucet", "TurnFaucet", "regular"),
    ("pen", "Pen", "regular"), ("hammer", "Hammer", "regular"),
    ("stackcube", "StackCube-v1 (MS3, not in the paper)", "extra"),
    ("door-rgb", "Door, camera", "visual"), ("rollball-rgb", "RollBall, camera", "visual"),
    ("pusht-rgb", "PushT, camera", "visual"),
]
METHODS = [  # (key, name, NFEs per action at the paper's T_a = 8)
    ("dp-ddpm", "DP (DDPM-100)", "12.5"), ("dp-ddim1", "DP-DDIM-1", "0.125"), ("dp-ddim2", "DP-DDIM-2", "0.25"),
    ("dp-ddim4", "DP-DDIM-4", "0.5"), ("dp-ddim8", "DP-DDIM-8", "1"), ("edm", "DP-EDM-80", "20"),
    ("cp-cm1", "CP-1", "0.125"), ("cp-cm8", "CP-8", "1"), ("sdp-ddpm", "SDP", "6.25 (paper, 50 steps)"),
    ("sdp-ddim8", "SDP-DDIM-8", "1"), ("rnrdp", "RNR-DP", "1"),
]
WHY_EMPTY = {  # why a whole column has no measurement
    "rollball-rgb": "no camera RollBall pair",
    "pusht-rgb": "no camera PushT pair",
    "edm": "DP-EDM ships for Relocate and Door only (`checkpoints/relocate-edm`, `door-edm`)",
    "ddpm": "the DP-DDPM cells (100 NFEs a chunk) were not run for PushT and the ManiSkill2 tasks at this date",
}
ABLATE_ROWS = [  # (row, what it changes, paper's name)
    ("base", "the recipe: 60/40 mixture, f = 24, sample prediction, min-SNR, laddering", "Mixture / Laddering"),
    ("base-seed1", "the base at training seed 1 (a column of the base row)", None),
    ("linear", "schedule: 100% linear", "100% Linear"), ("random", "schedule: 100% random", "100% Random"),
    ("p33", "schedule: 67% random, 33% linear (SDP's split)", "67/33"),
    ("chunkwise", "schedule: chunk-wise, 8 slots per level (SDP's)", "Chunk-Wise"),
    ("base-noise-init", "init: pure noise (no retraining)", "Pure noise"),
    ("base-ladder-matched", "init: laddering with matched labels (no retraining)", None),
    ("f16", "f = 16", None), ("f32", "f = 32", None), ("f48", "f = 48", None),
    ("epsilon", "prediction: the noise (the paper's)", "Noise"), ("v", "prediction: v", None),
    ("uniform-loss", "loss: uniform MSE (the paper's)", None),
    ("slotdecay", "loss: slot j weighted 0.9^j (not the paper's; issue 27)", None),
]


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"


def _cell(successes: int, episodes: int, src: Path, how: str, commit: str) -> dict:
    return {"successes": int(successes), "episodes": int(episodes), "how": how, "commit": commit,
            "date": time.strftime("%Y-%m-%d", time.gmtime(src.stat().st_mtime)), "file": str(src)}


def _trained(folder: Path, row: str) -> dict:
    """What an ablation row's checkpoint records: its final loss and the buffer-use ratio
    (how far the executed action moves when the relay buffer is swapped between sessions,
    against swapping the observations; ``rnrdp.train.diagnostics``).  An init row without a
    checkpoint of its own (``base-noise-init``) reads its network's (``base.pt``)."""
    name = row
    while name and not (folder / f"{name}.pt").is_file():
        name = name.rpartition("-")[0]
    if not name:
        return {}
    from rnrdp.checkpoint import load_checkpoint

    prov = load_checkpoint(folder / f"{name}.pt").provenance
    return {"final_loss": prov.get("final_loss"), "buffer_ratio": (prov.get("buffer_use") or {}).get("ratio")}


def collect(root: Path, into: Path) -> dict:
    """Merges every evaluation under ``root`` into ``into`` (created if missing)."""
    cells = json.loads(into.read_text()) if into.is_file() else {}
    commit = _commit()
    blocks: dict[str, list[tuple[dict, Path]]] = {}
    known = {k for k, _, _ in TASKS}
    for js in sorted(root.glob("*/*.json")):
        if js.parent.name not in known:  # served/, ablate/ and any other run's folder
            continue
        r = json.loads(js.read_text())
        if "successes" in r:  # METHOD@SEED.json: a block of seeds, summed with the method's others
            blocks.setdefault(f"{js.parent.name}/{js.stem.split('@')[0]}", []).append((r, js))
    for key, rs in blocks.items():
        cells[key] = _cell(sum(r["successes"] for r, _ in rs), sum(r["episodes"] for r, _ in rs),
                           max((js for _, js in rs), key=lambda p: p.stat().st_mtime), "in process", commit)
    for rep in sorted(root.glob("served/*-sync/report.json")):
        r = json.loads(rep.read_text())
        name = rep.parent.name.removesuffix("-sync")
        n = int((r.get("settings") or {}).get("episodes") or 0)
        task = next((t for t, _, _ in sorted(TASKS, key=lambda t: -len(t[0])) if name.startswith(t + "-")), None)
        if task is None or not n:
            continue
        cells[f"{task}/{name[len(task) + 1:]}"] = _cell(round(r["success_rate"] * n), n, rep, "served", commit)
    for js in sorted(root.glob("ablate/*/*.json")):
        r = json.loads(js.read_text())
        if "successes" in r:
            c = _cell(r["successes"], r["episodes"], js, "in process", commit)
            c.update(_trained(js.parent, js.stem))
            cells[f"ablate-{js.parent.name}/{js.stem}"] = c
    into.parent.mkdir(parents=True, exist_ok=True)
    into.write_text(json.dumps(dict(sorted(cells.items())), indent=1) + "\n")
    return cells


def fmt(c: dict | None) -> str:
    if c is None:
        return "–"
    lo, hi = wilson_interval(c["successes"], c["episodes"])
    return f"**{100 * c['successes'] / c['episodes']:.0f}%** [{100 * lo:.0f}, {100 * hi:.0f}] ({c['episodes']})"


def paper(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f}%"


def method_table(cells: dict, group: str) -> list[str]:
    tasks = [(k, n) for k, n, g in TASKS if g == group]
    out = ["| method | NFEs/a | " + " | ".join(n for _, n in tasks) + " |", "|---|---|" + "---|" * len(tasks)]
    for m, name, nfe in METHODS:
        row = [f"{fmt(cells.get(f'{t}/{m}'))}<br>paper {paper(PAPER.get(t, {}).get(m))}" for t, _ in tasks]
        if any(not r.startswith("–<br>paper –") for r in row):
            out.append(f"| {name} | {nfe} | " + " | ".join(row) + " |")
    return out


def pooled(cs: list[dict]) -> dict | None:
    return {"successes": sum(c["successes"] for c in cs), "episodes": sum(c["episodes"] for c in cs)} if cs else None


def ratios(cs: list[dict]) -> str:
    rs = [f"{c['buffer_ratio']:.2f}" for c in cs if c.get("buffer_ratio") is not None]
    return " / ".join(rs) if rs else "–"


def ablation_table(cells: dict, task: str, study: str) -> list[str]:
    """One row per ablation: each training seed's cell (``ROW`` is seed 0, ``ROW-seedN``
    seed N), the seeds pooled, and the paper's number."""
    seeds = sorted({int(k.rsplit("-seed", 1)[1]) for k in cells
                    if k.startswith(f"ablate-{study}/") and k.rsplit("-seed", 1)[-1].isdigit()})
    cols = [0, *seeds]
    out = ["| row | what changes | " + " | ".join(f"seed {s}" for s in cols) + " | seeds pooled | buffer use | paper |",
           "|---|---|" + "---|" * (len(cols) + 3)]
    pap = PAPER_ABLATE.get(task, {})
    for row, what, pname in ABLATE_ROWS:
        if row == "base-seed1":
            continue
        cs = [cells.get(f"ablate-{study}/{row}" + (f"-seed{s}" if s else "")) for s in cols]
        if not any(cs):
            continue
        got = [c for c in cs if c]
        pv = pap.get(row)
        out.append(f"| {row} | {what} | " + " | ".join(fmt(c) for c in cs)
                   + f" | {fmt(pooled(got)) if len(got) > 1 else '–'} | {ratios(got)} | "
                   + f"{paper(pv)}{f' ({pname})' if pname and pv is not None else ''} |")
    return out


def plot(cells: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    import numpy as np

    pairs = [(k, n) for k, n, _ in TASKS if f"{k}/rnrdp" in cells]
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(pairs)), 3.8), dpi=110)
    x = np.arange(len(pairs))
    series = [("rnrdp", "RNR-DP", "tab:blue"), ("dp-ddim8", "DP-DDIM-8", "tab:orange"), ("dp-ddpm", "DP-DDPM", "tab:red")]
    w = 0.13
    for i, (m, label, colour) in enumerate(series):
        ours = [cells.get(f"{k}/{m}") for k, _ in pairs]
        ys = [100 * c["successes"] / c["episodes"] if c else np.nan for c in ours]
        err = np.array([[y - 100 * wilson_interval(c["successes"], c["episodes"])[0],
                         100 * wilson_interval(c["successes"], c["episodes"])[1] - y] if c else [0, 0]
                        for y, c in zip(ys, ours)]).T
        ax.bar(x + (2 * i - 2.5) * w, ys, w, yerr=err, color=colour, label=f"{label}, ours", capsize=2)
        pv = [100 * PAPER.get(k, {}).get(m, np.nan) for k, _ in pairs]
        ax.bar(x + (2 * i - 1.5) * w, pv, w, color=colour, alpha=0.35, hatch="//", label=f"{label}, paper")
    ax.set_xticks(x, [n.split(" (")[0] for _, n in pairs], fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title("Lock-step success: this project (95% CI) beside the paper", fontsize=10)
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)


def render(cells: dict, out: Path, png: Path, command: str) -> str:
    dates = sorted({c["date"] for c in cells.values()})
    commits = sorted({c["commit"] for c in cells.values()})
    lines = [
        "# The paper's tables, beside this project's",
        "",
        '!!! note "Dated note"',
        f"    Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} at `{_commit()}` by "
        f"`{command}`, from {len(cells)} cells measured {dates[0] if dates else '-'} to "
        f"{dates[-1] if dates else '-'} (commits {', '.join(f'`{c}`' for c in commits)}).",
        "",
        "Every cell is lock-step (each action computed before the simulator steps), which is how the "
        "paper evaluates; the real-time results are on their own pages. **Bold**: our success rate, its "
        "95% Wilson interval and the episode count (seeds from 1000). Below it: the paper's mean over "
        "1000 episodes. The budgets differ: the paper trains f = 84 networks of 64-128-256 for up to 1M "
        "iterations on GPUs; ours are 32-64-128 at 12000 iterations on one CPU core "
        "(`scripts/train-shipped.sh`), on demos from this project's own observation-driven experts, "
        "so compare the orderings, not the levels. NFEs/a is at the paper's T_a = 8; RollBall's DP "
        "executes 4 actions a chunk and PushT's 1 (the paper's Table 12), so there DDIM-8 costs 2 and 8.",
        "",
        f"![RNR-DP and DP, ours and the paper's]({png.name if png.parent == out.parent else png})",
        "",
    ]
    for group, title in (("responsive", "Response-sensitive tasks (the paper's Table 1 and the SDP table)"),
                         ("regular", "Regular tasks (the paper's Table 3, the SDP table)"),
                         ("visual", "Camera observations (the paper's Table 2)"),
                         ("extra", "Beyond the paper")):
        lines += [f"## {title}", "", *method_table(cells, group), ""]
    empty = [f"- **{k}**: {why}" for k, why in WHY_EMPTY.items()]
    lines += ["Empty cells:", "", *empty, "- any other: that task ships no checkpoint of that kind", ""]
    for study in sorted({k.split("/")[0].removeprefix("ablate-") for k in cells if k.startswith("ablate-")}):
        task, _, iters = study.rpartition("-")
        lines += [f"## Ablations: {task.capitalize()}, {iters} iterations per row (the paper's Tables 4-6)", "",
                  *ablation_table(cells, task, study), "",
                  "The paper's base is f = 84 with noise prediction, ours f = 24 with sample prediction. So "
                  f"for prediction the pairs are: our base (sample) against the paper's \"Action\" row "
                  f"({paper(PAPER_ACTION_PREDICTION.get(task))}), our `epsilon` row against its base.", ""]
    text = "\n".join(lines)
    out.write_text(text)
    plot(cells, png)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="fold evaluation files into the measured cells")
    c.add_argument("root", type=Path)
    c.add_argument("--into", type=Path, default=Path("docs/paper-tables.json"))
    r = sub.add_parser("render", help="write the results page and its PNG")
    r.add_argument("measured", type=Path, nargs="?", default=Path("docs/paper-tables.json"))
    r.add_argument("--out", type=Path, default=Path("docs/paper-tables.md"))
    r.add_argument("--png", type=Path, default=Path("docs/paper-tables.png"))
    r.add_argument("--command", default="bash scripts/results.sh")
    args = ap.parse_args(argv)
    if args.cmd == "collect":
        if not args.root.is_dir():
            raise SystemExit(f"paper_tables: no folder {args.root}")
        cells = collect(args.root, args.into)
        print(f"paper_tables: {len(cells)} cells in {args.into}")
        return 0
    if not args.measured.is_file():
        raise SystemExit(f"paper_tables: no measured cells at {args.measured} (run collect first)")
    render(json.loads(args.measured.read_text()), args.out, args.png, args.command)
    print(f"paper_tables: wrote {args.out} and {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
