"""rnrdp_sim: simulator clients of the rnrdp policy server (``rnrdp-client``).

:mod:`rnrdp_sim.envs` maps the paper's task names to Adroit / ManiSkill3 / ManiSkill2
envs, :mod:`rnrdp_sim.runner` runs lock-step and real-time episodes through
``rnrdp_client.PolicyClient``, :mod:`rnrdp_sim.report` and :mod:`rnrdp_sim.plots` write
the JSON report and PNGs.  Never imports torch.
"""
