"""The error of the training side: what ``rnrdp-train`` was asked to do cannot be done."""

from __future__ import annotations


class TrainError(ValueError):
    """A problem with what training was asked to do (rnrdp-train prints it as one line)."""
