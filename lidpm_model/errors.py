"""Errors the model package reports to users.

``lidpm_model`` does not import ``lidpm_data``, so it has its own base class; the command line treats
:class:`LidpmModelError` like ``lidpm_data.errors.LidpmError`` (one red line, exit status 2).
"""

from __future__ import annotations

from pathlib import Path


class LidpmModelError(Exception):
    """Base class of the model errors meant for users (bad checkpoint, bad training data)."""


class CheckpointError(LidpmModelError, ValueError):
    """A checkpoint that cannot be used: unreadable, truncated, another preset, missing entries."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)

    def __reduce__(self):  # pickle with (path, problem): errors travel between dask workers
        return (type(self), (self.path, self.problem))


class TrainingDataError(LidpmModelError, ValueError):
    """Training samples of the wrong shape or type, or too few of them for one batch."""


class SamplingError(CheckpointError):
    """Sampling with a checkpoint's network went wrong (the cloud diverged): names the checkpoint."""
