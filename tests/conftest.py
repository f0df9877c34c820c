"""Session-wide settings every test directory needs before anything is imported."""

import os

# MuJoCo picks its GL backend when ``mujoco`` is first imported, whichever test module does
# it first; the Adroit camera tests render offscreen, headless, so EGL (rnrdp_sim's default).
os.environ.setdefault("MUJOCO_GL", "egl")
