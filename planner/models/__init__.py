"""The four dynamics models of the paper's Table 1, built by name, saved in one file.

>>> model = build_model("crop_lstm", camera=camera, normalization=norm, crop_channels=32)
>>> enc = model.encode(image, state)        # once per plan, B = 1
>>> pred = model.rollout(enc, actions)      # K sequences, (K, H, 2)

A model file (``save_model``) is ``torch.save`` of a dict of tensors and plain
python types only (``torch.load(weights_only=True)`` opens it)::

    {"format": "cropnav-model", "version": 1, "name": str, "config": dict,
     "camera": dict (native camera, geometry.camera_to_dict),
     "normalization": dict, "state_dict": {str: Tensor}, "metadata": dict}
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import torch

from ..data import Normalization
from ..geometry import CameraModel, camera_from_dict, camera_to_dict
from .badgr import BadgrModified, BadgrModifiedConfig, BadgrOriginal, BadgrOriginalConfig
from .common import DynamicsModel, ModelConfig, Prediction
from .crop import CropImage, CropImageConfig, CropLSTM, CropLSTMConfig

__all__ = [
    "MODELS",
    "DynamicsModel",
    "ModelConfig",
    "Prediction",
    "BadgrOriginal",
    "BadgrOriginalConfig",
    "BadgrModified",
    "BadgrModifiedConfig",
    "CropImage",
    "CropImageConfig",
    "CropLSTM",
    "CropLSTMConfig",
    "build_model",
    "model_to_dict",
    "model_from_dict",
    "save_model",
    "load_model",
]

MODELS: dict[str, type[DynamicsModel]] = {
    "badgr_original": BadgrOriginal,
    "badgr_modified": BadgrModified,
    "crop_image": CropImage,
    "crop_lstm": CropLSTM,
}

FORMAT = "cropnav-model"
VERSION = 1


def build_model(
    name: str, *, camera: CameraModel, normalization: Normalization | None = None, **config
) -> DynamicsModel:
    """A fresh model by registry name; ``config`` are fields of its config dataclass."""
    try:
        cls = MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose from {sorted(MODELS)}") from None
    cfg = cls.config_class(**config)
    return cls(config=cfg, camera=camera, normalization=normalization)


def model_to_dict(model: DynamicsModel, *, metadata: Mapping | None = None) -> dict:
    return {
        "format": FORMAT,
        "version": VERSION,
        "name": model.name,
        "config": model.config.to_dict(),
        "camera": camera_to_dict(model.camera),
        "normalization": model.normalization.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "metadata": dict(metadata or {}),
    }


def model_from_dict(d: Mapping, *, map_location: str | torch.device = "cpu") -> DynamicsModel:
    if d.get("format") != FORMAT:
        raise ValueError("not a cropnav model file")
    cls = MODELS[d["name"]]
    model = cls(
        config=cls.config_class.from_dict(d["config"]),
        camera=camera_from_dict(d["camera"]),
        normalization=Normalization.from_dict(d["normalization"]),
    )
    model.load_state_dict(d["state_dict"])
    return model.to(map_location)


def save_model(path: str | os.PathLike, model: DynamicsModel, *, metadata: Mapping | None = None) -> None:
    """Weights + config + camera + normalisation in one .pt file (atomic replace)."""
    tmp = f"{os.fspath(path)}.tmp"
    torch.save(model_to_dict(model, metadata=metadata), tmp)
    os.replace(tmp, path)


def load_model(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> DynamicsModel:
    """The model in ``path``, in eval mode."""
    d = torch.load(path, map_location="cpu", weights_only=True)
    return model_from_dict(d, map_location=map_location).eval()
