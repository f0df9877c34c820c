"""rnrdp_sim: simulator clients of the rnrdp policy server (``rnrdp-client``).

:mod:`rnrdp_sim.envs` maps the paper's task names to Adroit / ManiSkill3 / ManiSkill2
envs, :mod:`rnrdp_sim.runner` runs lock-step and real-time episodes through
``rnrdp_client.PolicyClient``, :mod:`rnrdp_sim.report` and :mod:`rnrdp_sim.plots` write
the JSON report and PNGs.  Never imports torch.
"""

import os as _os

# MuJoCo picks its GL backend once, when ``mujoco`` is first imported, and its default
# (GLFW) needs a display; every rnrdp_sim entry point may render Adroit cameras
# (rnrdp_sim.cameras), so headless EGL is the default before anything imports mujoco.
_os.environ.setdefault("MUJOCO_GL", "egl")
