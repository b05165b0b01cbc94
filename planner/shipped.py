"""Where the files this project ships live: package data, found with importlib.resources.

The same lookup works in a checkout (an editable install) and in an installed
wheel, so nothing depends on where the source folders sit on disk.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["weights_dir", "samples_dir"]


def _data(name: str) -> Path:
    # pip unpacks wheels, so package data is always a real folder on disk
    return Path(str(resources.files(__package__).joinpath(name)))


def weights_dir() -> Path:
    """planner/weights: the shipped models (NAME.pt, with NAME.md saying how each was made)."""
    return _data("weights")


def samples_dir() -> Path:
    """planner/samples: the sample frame the examples plan on."""
    return _data("samples")
