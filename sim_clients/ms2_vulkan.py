"""The Vulkan side of ManiSkill2: the project's layer for sapien 2 on lavapipe.

sapien 2.2.2 builds its Vulkan renderer even for state observations and always asks
for ``VK_KHR_external_semaphore_fd`` (it only uses it for CUDA interop).  Mesa 25.0's
lavapipe lacks it, so device creation fails with ``ErrorExtensionNotPresent``.
``scripts/setup-ms2.sh`` builds ``deploy/vk-layer/`` into the ManiSkill2 venv; this
module turns that layer on for the current process only (``VK_LAYER_PATH`` and
``VK_INSTANCE_LAYERS``), so ManiSkill3 and everything else never sees it.  On a driver
that has the extension the layer passes everything through.

    python -m rnrdp_sim.ms2_vulkan      # creates a sapien 2 renderer and says on what

Nothing here imports sapien at module level.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

LAYER_NAME = "VK_LAYER_RNRDP_fake_external_semaphore_fd"
MANIFEST = "rnrdp_fake_ext.json"
# Where scripts/setup-ms2.sh puts the built layer, relative to the venv's prefix.
LAYER_SUBDIR = Path("share") / "rnrdp" / "vk-layer"
SETUP_HINT = "run scripts/setup-ms2.sh (as root, from the repository root)"


def layer_dir() -> Path | None:
    """The folder holding the layer's manifest: ``$RNRDP_MS2_VK_LAYER_DIR`` or the venv's."""
    env = os.environ.get("RNRDP_MS2_VK_LAYER_DIR")
    cand = Path(env) if env else Path(sys.prefix) / LAYER_SUBDIR
    return cand if (cand / MANIFEST).is_file() else None


def _prepend(var: str, value: str, sep: str) -> None:
    parts = [p for p in os.environ.get(var, "").split(sep) if p]
    if value not in parts:
        os.environ[var] = sep.join([value, *parts])


def enable_layer() -> Path | None:
    """Turn the layer on for this process (before sapien makes its instance); its folder, or None."""
    d = layer_dir()
    if d is None:
        return None
    _prepend("VK_LAYER_PATH", str(d), os.pathsep)
    _prepend("VK_INSTANCE_LAYERS", LAYER_NAME, os.pathsep)
    return d


def vulkan_failure_message(exc: BaseException, layer: Path | None) -> str:
    """What to do when sapien 2 cannot create its renderer."""
    text = f"{type(exc).__name__}: {exc}"
    if "ExtensionNotPresent" in text and layer is None:
        return (
            f"sapien 2 cannot create its Vulkan device ({text}): the driver lacks "
            "VK_KHR_external_semaphore_fd and the project's Vulkan layer is not built "
            f"(no {Path(sys.prefix) / LAYER_SUBDIR / MANIFEST}); {SETUP_HINT}."
        )
    return (
        f"sapien 2 (ManiSkill2) needs a Vulkan device even for state observations, and none was usable ({text}). "
        "On a machine without a GPU install Mesa lavapipe and the project's layer: "
        f"{SETUP_HINT}; check with: vulkaninfo --summary (it should list 'llvmpipe'). "
        "With a GPU, install its vendor's Vulkan driver."
    )


def check_renderer() -> str:
    """Create a sapien 2 renderer as ManiSkill2 does; the device it got. Raises on failure."""
    enable_layer()
    import sapien.core as sapien

    engine = sapien.Engine()
    renderer = sapien.SapienRenderer()
    engine.set_renderer(renderer)
    try:
        import subprocess

        out = subprocess.run(["vulkaninfo", "--summary"], capture_output=True, text=True, timeout=60).stdout
        names = [ln.split("=", 1)[1].strip() for ln in out.splitlines() if "deviceName" in ln]
    except (OSError, subprocess.SubprocessError):
        names = []
    return names[0] if names else "a Vulkan device"


def main() -> int:
    layer = layer_dir()
    try:
        device = check_renderer()
    except Exception as e:  # noqa: BLE001 - one line, no traceback
        print(f"rnrdp ms2 check: {vulkan_failure_message(e, layer)}", file=sys.stderr)
        return 3
    via = f" through {LAYER_NAME} ({layer})" if layer else ""
    print(f"sapien 2 renderer created on {device}{via}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
