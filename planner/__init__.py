"""cropnav's bottom layer: geometry, labelling, models, training. Pure computation.

The learning API is re-exported lazily (PEP 562), so that ``import planner.geometry``
in the agent does not pay for importing torch::

    from planner import build_model, load_model, make_samples, ShardWriter
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    # labelling (numpy only)
    "EpisodeStreams": "planner.labels",
    "LabelConfig": "planner.labels",
    "Samples": "planner.labels",
    "STATE_NAMES": "planner.labels",
    "make_samples": "planner.labels",
    "make_state": "planner.labels",
    # data sets
    "Normalization": "planner.data",
    "ShardWriter": "planner.data",
    "ShardDataset": "planner.data",
    "split_indices": "planner.data",
    "resize_rgbd": "planner.data",
    "rgbd_to_tensor": "planner.data",
    # models
    "MODELS": "planner.models",
    "Prediction": "planner.models",
    "build_model": "planner.models",
    "save_model": "planner.models",
    "load_model": "planner.models",
    # training
    # (planner.train.train is not re-exported: the name is the submodule's)
    "TrainConfig": "planner.train",
    "evaluate": "planner.train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'planner' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
