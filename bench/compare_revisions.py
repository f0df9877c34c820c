"""Run one benchmark against two revisions of the project, side by side in one run.

A refactor claims that the project's own measurements do not move; this measures both
revisions with the **same** benchmark script (the working tree's), on the same machine, in
alternating rounds (A B B A ...), so background load hits both alike::

    .venv/bin/python bench/compare_revisions.py --base 33c51a0 --rounds 2 -- \\
        bench/bench_server.py --quick --skip scale,memory --bound

Each revision's packages are made importable from a folder of symlinks named after their
import names (read from that revision's ``pyproject.toml`` ``package-dir``), put first on
``PYTHONPATH``; the working tree is measured the same way, so neither side runs through the
editable install's finder and the other does not.  The base revision is taken with
``git archive`` into a temporary folder; nothing in the working tree changes.

The benchmark must accept ``--json FILE``.  Printed: for every numeric figure whose JSON
path matches ``--keys`` (a regex), the median over rounds for base and head and the ratio
head / base.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import statistics
import subprocess
import sys
import tarfile
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def import_root(src: Path, dest: Path) -> Path:
    """``dest`` with one symlink per top-level package of the checkout ``src``."""
    meta = tomllib.loads((src / "pyproject.toml").read_text())
    setup = meta.get("tool", {}).get("setuptools", {})
    mapping = dict(setup.get("package-dir", {}))
    for pkg in setup.get("packages", []):
        top = pkg.split(".")[0]
        mapping.setdefault(top, top)
    dest.mkdir(parents=True, exist_ok=True)
    for name, folder in mapping.items():
        if not name:
            continue
        target = (src / folder).resolve()
        if not target.is_dir():
            raise SystemExit(f"compare_revisions: {src}: package {name!r} maps to missing folder {folder!r}")
        (dest / name).symlink_to(target)
    return dest


def extract(rev: str, dest: Path) -> Path:
    try:
        blob = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"compare_revisions: git archive {rev}: {e.stderr.decode().strip()}") from None
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def flatten(obj, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out[prefix] = float(obj)
    return out


def run_side(label: str, path_root: Path, cmd: list[str], out_json: Path, log: Path) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(path_root), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    with log.open("a") as fh:
        fh.write(f"\n===== {label}: {' '.join(cmd)}\n")
        fh.flush()
        # cwd outside both checkouts: a child started with -c or -m puts cwd first on sys.path,
        # and the working tree's own rnrdp/ would shadow the base's there
        script = [str((ROOT / cmd[0]).resolve()), *cmd[1:]]
        rc = subprocess.run([sys.executable, *script, "--json", str(out_json)], cwd=out_json.parent, env=env,
                            stdout=fh, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        raise SystemExit(f"compare_revisions: the {label} run exited {rc}; see {log}")
    return flatten(json.loads(out_json.read_text()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="the revision to compare against (a commit, tag or branch)")
    ap.add_argument("--rounds", type=int, default=2, help="pairs of runs (default 2: base head head base)")
    ap.add_argument("--keys", default=r"(^|\.)(median|p50|ratio|overhead)|_ms$|ratio",
                    help="regex on the JSON paths to print (default: medians, ratios, ms figures)")
    ap.add_argument("--log", default=None, help="where the benchmark's own output goes (default: a temp file)")
    ap.add_argument("bench", nargs=argparse.REMAINDER, help="-- then the benchmark script and its arguments")
    args = ap.parse_args(argv)
    cmd = args.bench[1:] if args.bench[:1] == ["--"] else args.bench
    if not cmd:
        ap.error("give the benchmark after --, e.g. -- bench/bench_server.py --quick")
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1 (got {args.rounds})")
    tmp = Path(tempfile.mkdtemp(prefix="rnrdp-revs-"))
    base_src = extract(args.base, tmp / "base-src")
    roots = {"base": import_root(base_src, tmp / "base-path"), "head": import_root(ROOT, tmp / "head-path")}
    log = Path(args.log) if args.log else tmp / "bench.log"
    print(f"# base {args.base} from {base_src}; head = the working tree {ROOT}; bench output in {log}", flush=True)
    runs: dict[str, list[dict[str, float]]] = {"base": [], "head": []}
    order = []
    for r in range(args.rounds):
        order += ["base", "head"] if r % 2 == 0 else ["head", "base"]
    for i, side in enumerate(order):
        print(f"# run {i + 1}/{len(order)}: {side}", flush=True)
        runs[side].append(run_side(side, roots[side], cmd, tmp / f"{side}-{i}.json", log))
    pat = re.compile(args.keys)
    keys = sorted(k for k in set(runs["base"][0]) & set(runs["head"][0]) if pat.search(k))
    width = max((len(k) for k in keys), default=10)
    print(f"\n{'figure':<{width}}  {'base':>10}  {'head':>10}  {'head/base':>9}   (medians over {args.rounds} runs each)")
    for k in keys:
        b = statistics.median(r[k] for r in runs["base"] if k in r)
        h = statistics.median(r[k] for r in runs["head"] if k in r)
        ratio = f"{h / b:9.3f}" if b else "        -"
        print(f"{k:<{width}}  {b:10.4g}  {h:10.4g}  {ratio}")
    missing = sorted(set(runs["base"][0]) ^ set(runs["head"][0]))
    if missing:
        print(f"# figures in only one side: {', '.join(missing[:20])}{' ...' if len(missing) > 20 else ''}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
