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

import ctypes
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


class _InstanceCreateInfo(ctypes.Structure):
    _fields_ = [
        ("sType", ctypes.c_uint32), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
        ("pApplicationInfo", ctypes.c_void_p), ("enabledLayerCount", ctypes.c_uint32),
        ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
        ("ppEnabledExtensionNames", ctypes.c_void_p),
    ]


def vulkan_problem() -> str | None:
    """Why no Vulkan device is usable, or None when one is (the loader asked directly).

    sapien 2 does not fail cleanly without a driver: it warns "Vulkan is incompatible with
    your driver" and later crashes, so ManiSkill2 envs ask the loader first.
    """
    try:
        vk = ctypes.CDLL("libvulkan.so.1")
    except OSError:
        return "the Vulkan loader libvulkan.so.1 is not installed"
    vk.vkCreateInstance.argtypes = [ctypes.POINTER(_InstanceCreateInfo), ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p)]
    vk.vkEnumeratePhysicalDevices.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint32), ctypes.c_void_p]
    vk.vkDestroyInstance.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    info = _InstanceCreateInfo(sType=1)  # VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO
    inst = ctypes.c_void_p()
    res = vk.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(inst))
    if res != 0:
        return f"vkCreateInstance failed with VkResult {res} (no Vulkan driver found)"
    try:
        n = ctypes.c_uint32(0)
        res = vk.vkEnumeratePhysicalDevices(inst, ctypes.byref(n), None)
        if res != 0 or n.value == 0:
            return f"the Vulkan driver lists no device (VkResult {res}, {n.value} devices)"
    finally:
        vk.vkDestroyInstance(inst, None)
    return None


def vulkan_failure_message(exc: BaseException | str, layer: Path | None) -> str:
    """What to do when sapien 2 cannot create its renderer."""
    text = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"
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
    problem = vulkan_problem()
    if problem:
        raise RuntimeError(problem)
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
