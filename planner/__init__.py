"""cropnav's bottom layer: geometry, labelling, models, training. Pure computation.

The public API (planner/_api.py, docs/API.md): load a model, plan one step from an
RGB-D frame, a state and a goal, predict given command sequences::

    import planner

    model = planner.load_model("crop_lstm")       # shipped name, .pt path, or "bicycle"
    frame = planner.load_frame()                  # the shipped sample frame
    plan = planner.plan(model, rgb=frame.rgb, depth=frame.depth, state=frame.state, goal=frame.goal)
    plan.commands, plan.trajectories.positions, plan.costs

Everything is re-exported lazily (PEP 562), so that ``import planner.geometry``
in the agent does not pay for importing torch::

    from planner import build_model, load_model, make_samples, ShardWriter
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    # the public API
    "Frame": "planner._api",
    "Plan": "planner._api",
    "RobotState": "planner._api",
    "Trajectories": "planner._api",
    "load_frame": "planner._api",
    "load_model": "planner._api",  # by name or path (planner.models.load_model: a path)
    "model_names": "planner._api",
    "plan": "planner._api",
    "predict": "planner._api",
    # what the API's arguments are made of
    "CameraModel": "planner.geometry",
    "COST_NAMES": "planner.cost",
    "CostWeights": "planner.cost",
    "SamplerConfig": "planner.sampler",
    "make_sampler": "planner.sampler",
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
