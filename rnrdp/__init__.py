"""rnrdp: Responsive Noise-Relaying Diffusion Policy.

Core library: noise schedule (:mod:`rnrdp.schedule`), denoiser (:mod:`rnrdp.model`),
relay-buffer policy (:mod:`rnrdp.relay`), Diffusion Policy baseline (:mod:`rnrdp.dp`),
checkpoints (:mod:`rnrdp.checkpoint`), data loaders (:mod:`rnrdp.data`) and training
(:mod:`rnrdp.train`).
"""

__version__ = "0.1.0"
