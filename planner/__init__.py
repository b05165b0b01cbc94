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
    "Frame": "cropnav.planner._api",
    "Plan": "cropnav.planner._api",
    "RobotState": "cropnav.planner._api",
    "Trajectories": "cropnav.planner._api",
    "load_frame": "cropnav.planner._api",
    "load_model": "cropnav.planner._api",  # by name or path (planner.models.load_model: a path)
    "model_names": "cropnav.planner._api",
    "plan": "cropnav.planner._api",
    "predict": "cropnav.planner._api",
    # what the API's arguments are made of
    "CameraModel": "cropnav.planner.geometry",
    "COST_NAMES": "cropnav.planner.cost",
    "CostWeights": "cropnav.planner.cost",
    "SamplerConfig": "cropnav.planner.sampler",
    "make_sampler": "cropnav.planner.sampler",
    # labelling (numpy only)
    "EpisodeStreams": "cropnav.planner.labels",
    "LabelConfig": "cropnav.planner.labels",
    "Samples": "cropnav.planner.labels",
    "STATE_NAMES": "cropnav.planner.labels",
    "make_samples": "cropnav.planner.labels",
    "make_state": "cropnav.planner.labels",
    # data sets
    "Normalization": "cropnav.planner.data",
    "ShardWriter": "cropnav.planner.data",
    "ShardDataset": "cropnav.planner.data",
    "split_indices": "cropnav.planner.data",
    "resize_rgbd": "cropnav.planner.data",
    "rgbd_to_tensor": "cropnav.planner.data",
    # models
    "MODELS": "cropnav.planner.models",
    "Prediction": "cropnav.planner.models",
    "build_model": "cropnav.planner.models",
    "save_model": "cropnav.planner.models",
    # training
    # (planner.train.train is not re-exported: the name is the submodule's)
    "TrainConfig": "cropnav.planner.train",
    "evaluate": "cropnav.planner.train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'planner' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
