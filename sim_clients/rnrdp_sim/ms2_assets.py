"""PartNet-Mobility models for PushChair / TurnFaucet: the real ones, or the project's stand-ins.

The real models cannot be downloaded everywhere, so the project generates **stand-in
assets**: a few swivel chairs with casters and a few faucets with a revolute handle,
written as ManiSkill2 expects them (``<dir>/partnet_mobility/dataset/<id>/`` with
``mobility_fixed.urdf`` or ``mobility_cvx.urdf``, OBJ meshes, one convex part per
collision file) under ids of their own (``rnrdp-chair-*``, ``rnrdp-faucet-*``), with
their meta entries in a json of their own beside the package's
(``<dir>/partnet_mobility/meta/info_*_rnrdp_standin.json``).  Nothing real is touched.

What the env code reads, and so what the stand-ins give it:

* PushChair-v1 classifies chair links by their **visual-body names** (``wheel``,
  ``seat``, ``leg`` / ``foot``; exactly one seat link and one support link), takes the
  first link as the root it judges (standing, static, near the target), damps the
  revolute joint whose parent link name has ``helper`` (the seat's swivel), and places
  the chair from its meta entry's ``position`` / ``rotation`` / ``initial_qpos``.
* TurnFaucet-v0 takes its switch links from the meta entry's ``semantics``
  (``[link, "hinge", "switch"]``), needs a revolute joint with limits on each, and
  scales the model by ``scale`` and lifts it by ``offset``.

:func:`models_for` picks the real models where ``$MS2_ASSET_DIR`` holds them, else
stand-ins written there (``rnrdp-demos ms2-assets``), else the stand-ins of the **cache
folder** :func:`standin_cache` (``${XDG_CACHE_HOME:-~/.cache}/rnrdp/ms2-assets``), which
it writes on first use (about 0.1 s; :attr:`Models.written` says so, and the env prints one
notice line).  The cache, not ``$MS2_ASSET_DIR``: that folder is the user's, for real
models (mani_skill2's downloader writes there), and its default ``./data`` is relative to
wherever the command runs, so writing there would leave one copy per working folder.
``RNRDP_MS2_STANDINS=0`` turns the cache off (real models or an error).  Only numpy and
the standard library are used here.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

STANDIN_LABEL = "stand-in assets"
REAL_LABEL = "PartNet-Mobility"
# env id -> (package meta json, stand-in meta json, urdf file names the env accepts)
META = {
    "PushChair-v1": ("info_chair_train.json", "info_chair_rnrdp_standin.json", ("mobility_cvx.urdf", "mobility_fixed.urdf")),
    "TurnFaucet-v0": ("info_faucet_train.json", "info_faucet_rnrdp_standin.json", ("mobility_cvx.urdf",)),
}


# Bump when the stand-ins the generator writes change: a cache of another version is rewritten.
STANDIN_VERSION = 1
STAMP = "rnrdp_standin_version.json"
CACHE_SWITCH = "RNRDP_MS2_STANDINS"  # "0" / "off" / "no": never write or use the cache


class AssetsMissing(RuntimeError):
    """Neither the real models nor the stand-ins are under the asset folder, and the cache is off or unwritable."""


@dataclass
class Models:
    label: str  # REAL_LABEL or STANDIN_LABEL
    ids: list[str]
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    root: Path | None = None  # the folder the models are in
    written: bool = False  # this call wrote the stand-ins into the cache


def asset_dir() -> Path:
    """ManiSkill2's asset folder: ``$MS2_ASSET_DIR``, default ``./data`` (as mani_skill2 has it)."""
    return Path(os.environ.get("MS2_ASSET_DIR", "data"))


def standin_cache() -> Path:
    """The stand-ins' cache folder: ``$XDG_CACHE_HOME/rnrdp/ms2-assets``, default ``~/.cache/rnrdp/ms2-assets``."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    # the XDG spec: a relative value is invalid and is ignored
    root = Path(base) if os.path.isabs(base) else Path.home() / ".cache"
    return root / "rnrdp" / "ms2-assets"


def cache_enabled() -> bool:
    return os.environ.get(CACHE_SWITCH, "1").strip().lower() not in ("0", "off", "no", "false")


def _package_meta(name: str) -> Path:
    import mani_skill2

    return Path(mani_skill2.PACKAGE_ASSET_DIR) / "partnet_mobility" / "meta" / name


def _present(root: Path, ids, urdfs) -> list[str]:
    return [i for i in ids if any((root / "partnet_mobility" / "dataset" / str(i) / u).is_file() for u in urdfs)]


def _standins(root: Path, env_id: str) -> Models | None:
    """The stand-ins written under ``root`` for ``env_id``, or None."""
    _, standin_meta, urdfs = META[env_id]
    meta = root / "partnet_mobility" / "meta" / standin_meta
    if not meta.is_file():
        return None
    with open(meta) as f:
        ids = _present(root, sorted(json.load(f)), urdfs)
    if not ids:
        return None
    kw = dict(model_json=str(meta.resolve()), model_ids=ids,
              # the env looks for the models under $MS2_ASSET_DIR unless told where they are
              asset_root=str((root / "partnet_mobility" / "dataset").resolve()))
    return Models(STANDIN_LABEL, ids, kw, root=root)


def _cache_complete(cache: Path) -> bool:
    try:
        stamp = json.loads((cache / STAMP).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(stamp, dict) or stamp.get("version") != STANDIN_VERSION:
        return False
    return all(_standins(cache, env_id) is not None for env_id in META)


def ensure_standins(cache: Path) -> bool:
    """Write the stand-ins under ``cache`` unless a complete set of this version is there;
    whether this call wrote them.  Written beside it and renamed into place, so a second
    process running at the same time sees either nothing or the whole set."""
    cache = Path(cache)
    if _cache_complete(cache):
        return False
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp: Path | None = Path(tempfile.mkdtemp(prefix=f".{cache.name}-", dir=cache.parent))
    try:
        tmp.chmod(0o755)  # a folder like any other, not mkdtemp's private one
        write_standins(tmp)
        (tmp / STAMP).write_text(json.dumps({"version": STANDIN_VERSION}) + "\n")
        if _cache_complete(cache):  # another process finished first: its files may be in use
            return False
        if cache.exists():  # another version, or a set left half-written by hand
            old = Path(tempfile.mkdtemp(prefix=f".{cache.name}-old-", dir=cache.parent))
            os.rename(cache, old / "x")
            shutil.rmtree(old, ignore_errors=True)
        try:
            os.rename(tmp, cache)
        except OSError:
            if _cache_complete(cache):  # another process put its set there first
                return False
            raise
        tmp = None
        return True
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def models_for(env_id: str, root: Path | None = None, *, cache: Path | None = None) -> Models:
    """The models ``env_id`` will use and the env kwargs for them: real ones under ``root``
    (default :func:`asset_dir`), else stand-ins there, else those of ``cache`` (default
    :func:`standin_cache`, written when missing) unless ``$RNRDP_MS2_STANDINS`` is 0."""
    root = Path(root) if root is not None else asset_dir()
    real_meta, standin_meta, urdfs = META[env_id]
    with open(_package_meta(real_meta)) as f:
        real_ids = sorted(json.load(f))
    real = _present(root, real_ids, urdfs)
    if real:
        # Only the downloaded ones: the env refuses to start when any listed model is missing.
        return Models(REAL_LABEL, real, dict(model_ids=real), root=root)
    found = _standins(root, env_id)
    if found is not None:
        return found
    missing = (f"its PartNet-Mobility models are missing (none of {real_meta}'s ids under "
               f"{root}/partnet_mobility/dataset/, and no stand-ins in {root}/partnet_mobility/meta/{standin_meta})")
    if not cache_enabled():
        raise AssetsMissing(f"{missing}, and {CACHE_SWITCH}={os.environ.get(CACHE_SWITCH)} keeps the stand-in cache off")
    cache = Path(cache) if cache is not None else standin_cache()
    try:
        written = ensure_standins(cache)
    except OSError as e:
        raise AssetsMissing(f"{missing}, and the stand-ins cannot be written to {cache}: {e}") from None
    found = _standins(cache, env_id)
    if found is None:  # pragma: no cover - ensure_standins checked the whole set
        raise AssetsMissing(f"{missing}, and the stand-in cache {cache} is incomplete")
    found.written = written
    return found


# ---------------------------------------------------------------------------- meshes


def _box(half: tuple[float, float, float], center=(0.0, 0.0, 0.0)) -> tuple[list, list]:
    hx, hy, hz = half
    cx, cy, cz = center
    v = [(cx + sx * hx, cy + sy * hy, cz + sz * hz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    # vertex index = 4*ix + 2*iy + iz; faces wound outward
    f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5),  # -x, +x
         (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6),  # -y, +y
         (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]  # -z, +z
    return v, f


def _cylinder(radius: float, half_len: float, axis: str = "z", center=(0.0, 0.0, 0.0), n: int = 16):
    """A closed n-gon prism along ``axis`` (a convex stand-in for a cylinder)."""
    ring = [(radius * math.cos(2 * math.pi * k / n), radius * math.sin(2 * math.pi * k / n)) for k in range(n)]
    local = [(a, b, -half_len) for a, b in ring] + [(a, b, half_len) for a, b in ring] + [(0, 0, -half_len), (0, 0, half_len)]

    def place(a: float, b: float, h: float) -> tuple[float, float, float]:
        # cyclic permutations: rotations, so the winding stays outward
        return {"z": (a, b, h), "x": (h, a, b), "y": (b, h, a)}[axis]

    v = [tuple(c + o for c, o in zip(place(*p), center)) for p in local]
    f = []
    lo, hi = 2 * n, 2 * n + 1
    for k in range(n):
        k2 = (k + 1) % n
        f += [(k, k2, n + k2), (k, n + k2, n + k), (lo, k2, k), (hi, n + k, n + k2)]
    return v, f


def _write_obj(path: Path, part: tuple[list, list]) -> str:
    v, f = part
    with open(path, "w") as fh:
        fh.write("# rnrdp stand-in asset part\n")
        fh.writelines(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in v)
        fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    return path.name


class _Urdf:
    """Collects links and joints; every part is one OBJ used as visual and as convex collision."""

    def __init__(self, name: str, folder: Path):
        self.name, self.folder = name, folder
        (folder / "textured_objs").mkdir(parents=True, exist_ok=True)
        self.links: dict[str, list[str]] = {}
        self.joints: list[str] = []

    def part(self, link: str, visual_name: str, mesh: tuple[list, list]) -> None:
        fname = f"textured_objs/{link}-{visual_name}.obj"
        _write_obj(self.folder / fname, mesh)
        self.links.setdefault(link, []).append(
            f'    <visual name="{visual_name}"><origin xyz="0 0 0"/><geometry><mesh filename="{fname}"/></geometry></visual>\n'
            f'    <collision><origin xyz="0 0 0"/><geometry><mesh filename="{fname}"/></geometry></collision>\n'
        )

    def joint(self, name: str, kind: str, parent: str, child: str, xyz, axis=(0, 0, 1), limits=None) -> None:
        self.links.setdefault(child, [])
        lim = f'    <limit lower="{limits[0]:.6f}" upper="{limits[1]:.6f}" effort="100" velocity="10"/>\n' if limits else ""
        ax = f'    <axis xyz="{axis[0]} {axis[1]} {axis[2]}"/>\n' if kind != "fixed" else ""
        self.joints.append(
            f'  <joint name="{name}" type="{kind}">\n'
            f'    <origin xyz="{xyz[0]:.6f} {xyz[1]:.6f} {xyz[2]:.6f}" rpy="0 0 0"/>\n'
            f'{ax}    <parent link="{parent}"/>\n    <child link="{child}"/>\n{lim}  </joint>\n'
        )

    def write(self, filename: str) -> Path:
        body = "".join(f'  <link name="{n}">\n{"".join(parts)}  </link>\n' for n, parts in self.links.items())
        path = self.folder / filename
        with open(path, "w") as fh:
            fh.write(f'<?xml version="1.0"?>\n<!-- rnrdp stand-in asset, not a PartNet-Mobility model -->\n'
                     f'<robot name="{self.name}">\n{body}{"".join(self.joints)}</robot>\n')
        return path


# ---------------------------------------------------------------------------- chairs

# (leg reach, seat half-width, back height, caster trail) per stand-in chair
CHAIRS = [(0.36, 0.22, 0.35, 0.025), (0.38, 0.24, 0.40, 0.03), (0.34, 0.21, 0.30, 0.02)]
N_LEGS = 5
WHEEL_R = 0.03


def _chair(folder: Path, idx: int) -> dict[str, Any]:
    reach, seat_w, back_h, trail = CHAIRS[idx]
    u = _Urdf(f"rnrdp-chair-{idx}", folder)
    hub_z = 0.09
    # Root link: the star base with its legs and the gas-lift column ("leg" makes it the support).
    # a broad, heavy hub keeps the centre of mass low (the env gives every link one density)
    u.part("base", "leg-hub", _cylinder(0.09, 0.03, "z", (0, 0, hub_z)))
    u.part("base", "leg-column", _cylinder(0.025, 0.16, "z", (0, 0, hub_z + 0.17)))
    for k in range(N_LEGS):
        a = 2 * math.pi * k / N_LEGS
        cx, cy = math.cos(a) * reach / 2, math.sin(a) * reach / 2
        # an axis-aligned box per leg, rotated by writing its corners directly
        v, f = _box((reach / 2, 0.02, 0.015))
        v = [(x * math.cos(a) - y * math.sin(a) + cx, x * math.sin(a) + y * math.cos(a) + cy, z + hub_z) for x, y, z in v]
        u.part("base", f"leg-{k}", (v, f))
        # caster: swivel about z at the leg tip, the wheel trailing behind the swivel axis
        tip = (math.cos(a) * reach, math.sin(a) * reach, hub_z - 0.02)
        u.joint(f"caster_swivel_{k}", "continuous", "base", f"caster_{k}", tip, (0, 0, 1))
        u.part(f"caster_{k}", "caster-fork", _box((0.012, 0.012, 0.012), (trail / 2, 0, -0.012)))
        u.joint(f"wheel_axle_{k}", "continuous", f"caster_{k}", f"wheel_{k}",
                (trail, 0, -(tip[2] - WHEEL_R)), (0, 1, 0))
        u.part(f"wheel_{k}", "wheel", _cylinder(WHEEL_R, 0.012, "y"))
    # The swivel: a helper link on the column, the seat turning about z on it.
    top = hub_z + 0.34
    u.joint("lift", "fixed", "base", "helper", (0, 0, top))
    u.part("helper", "lift-piston", _cylinder(0.03, 0.02, "z"))
    u.joint("seat_swivel", "revolute", "helper", "seat", (0, 0, 0.02), (0, 0, 1), (-math.pi, math.pi))
    u.part("seat", "seat", _box((seat_w, seat_w, 0.03), (0, 0, 0.03)))
    u.part("seat", "backrest", _box((0.025, seat_w, back_h / 2), (-seat_w + 0.025, 0, 0.06 + back_h / 2)))
    u.write("mobility_fixed.urdf")
    n_dof = 2 * N_LEGS + 1
    return {
        "initial_qpos": [0.0] * n_dof,
        "partnet_mobility_id": f"rnrdp-chair-{idx}",
        "position": [0.0, 0.0, 0.005],  # the root's origin is on the floor; the env scales by 0.8
        "rotation": [1.0, 0.0, 0.0, 0.0],
        "rnrdp_standin": True,
    }


# ---------------------------------------------------------------------------- faucets

# (lever length, column height, upper limit in rad) per stand-in faucet
FAUCETS = [(0.11, 0.16, 1.2), (0.13, 0.18, 1.0), (0.10, 0.14, 1.4)]


def _faucet(folder: Path, idx: int) -> dict[str, Any]:
    lever, height, upper = FAUCETS[idx]
    u = _Urdf(f"rnrdp-faucet-{idx}", folder)
    u.part("base", "plate", _box((0.06, 0.06, 0.01), (0, 0, 0.01)))
    u.part("base", "column", _cylinder(0.025, height / 2, "z", (0, 0, 0.02 + height / 2)))
    u.part("base", "spout", _box((0.08, 0.015, 0.015), (0.08, 0, 0.02 + height * 0.8)))
    top = 0.02 + height
    # The handle turns about the column's axis, its lever pointing at the robot (-x) when closed.
    u.joint("joint_0", "revolute", "base", "link_0", (0, 0, top), (0, 0, 1), (0.0, upper))
    u.part("link_0", "handle-hub", _cylinder(0.02, 0.015, "z", (0, 0, 0.015)))
    u.part("link_0", "handle-lever", _box((lever / 2, 0.012, 0.012), (-lever / 2, 0, 0.03)))
    u.write("mobility_cvx.urdf")
    tip = top + 0.042
    return {
        "bbox": {"min": [-lever - 0.02, -0.06, 0.0], "max": [0.16, 0.06, tip]},
        "offset": [0.0, 0.0, 0.0],
        "scale": 1.0,
        "semantics": [["link_0", "hinge", "switch"], ["base", "free", "faucet_base"]],
        "rnrdp_standin": True,
    }


def write_standins(out: Path) -> dict[str, list[str]]:
    """Write the stand-in chairs and faucets under ``out``; which ids were written, per env."""
    out = Path(out)
    meta_dir = out / "partnet_mobility" / "meta"
    meta_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, list[str]] = {}
    for env_id, make, n, prefix in (("PushChair-v1", _chair, len(CHAIRS), "rnrdp-chair"),
                                    ("TurnFaucet-v0", _faucet, len(FAUCETS), "rnrdp-faucet")):
        entries = {}
        for i in range(n):
            mid = f"{prefix}-{i}"
            entries[mid] = make(out / "partnet_mobility" / "dataset" / mid, i)
        with open(meta_dir / META[env_id][1], "w") as fh:
            json.dump(entries, fh, indent=1)
            fh.write("\n")
        written[env_id] = sorted(entries)
    return written
