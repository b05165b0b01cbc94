"""Training data on disk: a sharded, memory-mapped sample store.

Format (``DIR`` is a data set; version 1)::

    DIR/index.json            what is in it (see below), rewritten at every flush
    DIR/shard_00000/          one folder per shard of up to ``shard_size`` samples
        rgb.npy        (n, h, w, 3) uint8    colour at model resolution
        depth_mm.npy   (n, h, w)    uint16   depth in mm along the optical axis,
                                             invalid/no return stored as depth_max
        state.npy      (n, S)       float32  s_t (planner.labels.STATE_NAMES)
        actions.npy    (n, H, 2)    float32  (speed m/s, steering rad) per step
        dp.npy         (n, H, 3)    float32  one-step position change, body h-1 frame
        dr.npy         (n, H, 3)    float32  one-step rotation, rotation vector
        bump.npy       (n, H)       float32  var of IMU z accel over the last 1 s
        positions.npy  (n, H, 3)    float32  P_h in the start frame (eval/plots)
        episode.npy    (n,)         int32    episode id (for the held-out split)
        stamp.npy      (n,)         float64  t, seconds on the log's clock

``index.json`` holds format/version, image_width/height, horizon, dt,
state_names, action_names, depth_max, the native ``camera`` (planner.geometry
camera_to_dict), ``count``, ``shards`` [{dir, count}], ``episodes``
{id: count}, running ``stats`` (mean/std per field, for normalisation) and
free-form ``metadata`` (source logs, labeller config).

Plain ``.npy`` files, one per field, so that :class:`ShardDataset` can
``np.load(mmap_mode="r")`` them: a sample read touches only its own bytes and
nothing is loaded up front, while random access (shuffling) stays possible.
A shard is written to a temporary folder and renamed when complete, so an
interrupted build leaves a readable data set of the shards finished so far.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .geometry import CameraModel, camera_from_dict, camera_to_dict
from .labels import ACTION_NAMES, STATE_NAMES

__all__ = [
    "FORMAT",
    "Normalization",
    "PhotometricAugment",
    "resize_rgbd",
    "rgbd_to_tensor",
    "ShardWriter",
    "ShardDataset",
    "split_indices",
    "estimate_normalization",
]

FORMAT = "cropnav-shards"
VERSION = 1
SAMPLE_FIELDS = ("state", "actions", "dp", "dr", "bump", "positions")
STAT_FIELDS = ("state", "actions", "dp", "dr", "bump")
# Smallest standard deviation used to scale a field: a label that never varies
# in the data (roll on flat ground) must not blow the normalised loss up.
STD_FLOOR = {"state": 1e-2, "actions": 1e-2, "dp": 1e-3, "dr": 1e-3, "bump": 1e-3}


@dataclasses.dataclass(kw_only=True)
class Normalization:
    """How raw inputs/outputs are scaled. Plain floats so it saves anywhere.

    Images: rgb -> (x/255 - rgb_mean) / rgb_std; depth -> clip(d, 0, depth_max)
    mapped linearly to [-1, 1] (no return = far). States and actions are
    standardised inside the models; the models' outputs are de-standardised
    with the label statistics, so every model speaks SI units.
    """

    state_mean: list[float] = dataclasses.field(default_factory=lambda: [0.0] * len(STATE_NAMES))
    state_std: list[float] = dataclasses.field(default_factory=lambda: [1.0] * len(STATE_NAMES))
    action_mean: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0])
    action_std: list[float] = dataclasses.field(default_factory=lambda: [1.0, 1.0])
    dp_mean: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    dp_std: list[float] = dataclasses.field(default_factory=lambda: [1.0, 1.0, 1.0])
    dr_mean: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    dr_std: list[float] = dataclasses.field(default_factory=lambda: [1.0, 1.0, 1.0])
    bump_mean: float = 0.0
    bump_std: float = 1.0
    rgb_mean: float = 0.5
    rgb_std: float = 0.25
    depth_max: float = 10.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> Normalization:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    @classmethod
    def from_stats(cls, stats: Mapping, *, depth_max: float = 10.0) -> Normalization:
        """From ``index.json``'s stats: {field: {"mean": [...], "std": [...]}}."""

        def ms(name):
            m = np.asarray(stats[name]["mean"], dtype=np.float64).reshape(-1)
            s = np.maximum(np.asarray(stats[name]["std"], dtype=np.float64).reshape(-1), STD_FLOOR[name])
            return [float(x) for x in m], [float(x) for x in s]

        sm, ss = ms("state")
        am, as_ = ms("actions")
        pm, ps = ms("dp")
        rm, rs = ms("dr")
        bm, bs = ms("bump")
        return cls(
            state_mean=sm,
            state_std=ss,
            action_mean=am,
            action_std=as_,
            dp_mean=pm,
            dp_std=ps,
            dr_mean=rm,
            dr_std=rs,
            bump_mean=bm[0],
            bump_std=bs[0],
            depth_max=float(depth_max),
        )


def resize_rgbd(
    rgb: np.ndarray, depth_m: np.ndarray, *, width: int, height: int, depth_max: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Native RGB (H, W, 3) uint8 and depth (H, W) metres to model resolution.

    Returns rgb uint8 (height, width, 3) and depth uint16 mm (height, width).
    Area averaging for both (anti-aliased); invalid depth (0, NaN, inf: no
    return, mostly sky) counts as depth_max before averaging. The dataset
    builder and the planner both call this, so training and deployment see the
    same pixels.
    """
    d = np.asarray(depth_m, dtype=np.float32)
    d = np.where(np.isfinite(d) & (d > 0), d, depth_max).clip(0.0, depth_max)
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float()
    xd = torch.from_numpy(np.ascontiguousarray(d))[None, None]
    if (rgb.shape[1], rgb.shape[0]) != (width, height):
        x = torch.nn.functional.interpolate(x, size=(height, width), mode="area")
        xd = torch.nn.functional.interpolate(xd, size=(height, width), mode="area")
    rgb_out = x[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
    depth_out = (xd[0, 0] * 1000.0).round().clamp(0, 65535).numpy().astype(np.uint16)
    return rgb_out, depth_out


def rgbd_to_tensor(rgb: np.ndarray, depth_mm: np.ndarray, *, norm: Normalization) -> torch.Tensor:
    """uint8 rgb (..., h, w, 3) + uint16 depth mm (..., h, w) -> float (..., 4, h, w) model input."""
    x = torch.as_tensor(np.asarray(rgb)).float()
    x = (x / 255.0 - norm.rgb_mean) / norm.rgb_std
    d = torch.as_tensor(np.asarray(depth_mm).astype(np.float32)) / 1000.0
    d = torch.where(d > 0, d, torch.full_like(d, norm.depth_max)).clamp(0, norm.depth_max)
    d = d / norm.depth_max * 2.0 - 1.0
    return torch.cat([x.movedim(-1, -3), d.unsqueeze(-3)], dim=-3).contiguous()


@dataclasses.dataclass(frozen=True, kw_only=True)
class PhotometricAugment:
    """Training-time jitter of a sample's colour (its depth is never touched),
    for looks the training worlds were not rendered in (Learning v2,
    docs/LEARNING.md). In this order, each drawn per sample:

    | step | what | default range |
    |---|---|---|
    | colour | torchvision ``ColorJitter``: brightness, contrast, saturation factors, hue shift | x [0.6, 1.4], x [0.7, 1.3], x [0.7, 1.3], +-0.04 turn |
    | shadows | with ``shadow_p``, 1-3 straight soft dark bands at any angle (trunk shadows) | p 0.5, darken by 25-60 %, 4-20 % of the width wide |
    | blur | with ``blur_p``, torchvision ``GaussianBlur`` (5 x 5) | p 0.3, sigma 0.1-1.2 px |

    Deterministic: sample ``index`` of ``epoch`` gets the draws of
    ``SeedSequence([seed, epoch, index])`` whatever the order, the batch or the
    DataLoader worker (torch's generator is forked, the caller's left as it was).
    """

    brightness: float = 0.4
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.04
    shadow_p: float = 0.5
    shadow_count: tuple[int, int] = (1, 3)
    shadow_darkness: tuple[float, float] = (0.25, 0.6)
    shadow_width: tuple[float, float] = (0.04, 0.2)  # fraction of the image width
    blur_p: float = 0.3
    blur_sigma: tuple[float, float] = (0.1, 1.2)
    seed: int = 0

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Mapping) -> PhotometricAugment:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown augmentation fields {sorted(unknown)}; choose from {sorted(names)}")
        kw: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kw)

    @functools.cached_property
    def _colour(self):
        from torchvision.transforms import v2

        return v2.ColorJitter(
            brightness=self.brightness, contrast=self.contrast, saturation=self.saturation, hue=self.hue
        )

    @functools.cached_property
    def _blur(self):
        from torchvision.transforms import v2

        return v2.GaussianBlur(kernel_size=5, sigma=self.blur_sigma)

    def __call__(self, rgb: np.ndarray, *, epoch: int, index: int) -> np.ndarray:
        """(h, w, 3) uint8 -> the jittered (h, w, 3) uint8."""
        seed = int(np.random.SeedSequence([self.seed, int(epoch), int(index)]).generate_state(1)[0])
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            x = self._colour(x)
            if float(torch.rand(())) < self.shadow_p:
                x = self._shadows(x)
            if float(torch.rand(())) < self.blur_p:
                x = self._blur(x)
        return x.permute(1, 2, 0).contiguous().numpy()

    def _shadows(self, x: torch.Tensor) -> torch.Tensor:
        _, h, w = x.shape
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
        light = torch.ones(h, w)

        def uniform(lo_hi):
            lo, hi = lo_hi
            return lo + (hi - lo) * float(torch.rand(()))

        lo, hi = self.shadow_count
        for _ in range(int(torch.randint(lo, hi + 1, ()))):
            u0, v0 = float(torch.rand(())) * w, float(torch.rand(())) * h
            theta = float(torch.rand(())) * math.pi
            half = 0.5 * uniform(self.shadow_width) * w
            dist = ((u - u0) * math.cos(theta) + (v - v0) * math.sin(theta)).abs()
            band = ((half - dist) / 1.5 + 0.5).clamp(0, 1)  # ~1.5 px soft edge
            light = light * (1 - uniform(self.shadow_darkness) * band)
        return (x.float() * light).round().clamp(0, 255).to(torch.uint8)


class _Running:
    """Sum / sum of squares per component, float64, for mean and std."""

    def __init__(self):
        self.n = 0
        self.s = None
        self.ss = None

    def add(self, x: np.ndarray, last_dim: int):
        x = np.asarray(x, dtype=np.float64).reshape(-1, last_dim)
        if self.s is None:
            self.s = np.zeros(last_dim)
            self.ss = np.zeros(last_dim)
        self.n += x.shape[0]
        self.s += x.sum(0)
        self.ss += (x * x).sum(0)

    def result(self) -> dict:
        if not self.n:
            return {"mean": [], "std": [], "count": 0}
        m = self.s / self.n
        v = np.maximum(self.ss / self.n - m * m, 0.0)
        return {"mean": m.tolist(), "std": np.sqrt(v).tolist(), "count": int(self.n)}


class ShardWriter:
    """Append samples to a data set folder; the dataset builder calls :meth:`add`.

    A sample is a mapping with ``rgb`` (h, w, 3) uint8 and ``depth_mm`` (h, w)
    uint16 at model resolution (see :func:`resize_rgbd`), ``state`` (S,),
    ``actions`` (H, 2), ``dp`` (H, 3), ``dr`` (H, 3), ``bump`` (H,), and
    optionally ``positions`` (H, 3), ``episode`` (int) and ``stamp`` (float).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        image_width: int,
        image_height: int,
        camera: CameraModel,
        horizon: int = 10,
        dt: float = 0.3,
        shard_size: int = 512,
        depth_max: float = 10.0,
        state_names: Sequence[str] = STATE_NAMES,
        metadata: Mapping | None = None,
        overwrite: bool = False,
    ):
        self.root = Path(root)
        if (self.root / "index.json").exists():
            if not overwrite:
                raise FileExistsError(f"{self.root} already holds a data set (pass overwrite=True)")
            shutil.rmtree(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.w, self.h, self.H = int(image_width), int(image_height), int(horizon)
        self.S = len(state_names)
        self.shard_size = int(shard_size)
        self.index: dict[str, Any] = {
            "format": FORMAT,
            "version": VERSION,
            "image_width": self.w,
            "image_height": self.h,
            "horizon": self.H,
            "dt": float(dt),
            "state_names": list(state_names),
            "action_names": list(ACTION_NAMES),
            "depth_max": float(depth_max),
            "camera": camera_to_dict(camera),
            "count": 0,
            "shards": [],
            "episodes": {},
            "stats": {},
            "metadata": dict(metadata or {}),
        }
        self._stats = {k: _Running() for k in STAT_FIELDS}
        self._buf: list[dict] = []
        self._closed = False

    @property
    def count(self) -> int:
        return self.index["count"] + len(self._buf)

    def add(self, sample: Mapping) -> None:
        if self._closed:
            raise RuntimeError("writer is closed")
        rgb = np.asarray(sample["rgb"], dtype=np.uint8)
        depth = np.asarray(sample["depth_mm"], dtype=np.uint16)
        if rgb.shape != (self.h, self.w, 3) or depth.shape != (self.h, self.w):
            raise ValueError(
                f"image must be {self.h}x{self.w} (rgb {rgb.shape}, depth {depth.shape}); resize with resize_rgbd"
            )
        rec: dict[str, Any] = {
            "rgb": rgb,
            "depth_mm": depth,
            "state": np.asarray(sample["state"], np.float32).reshape(self.S),
            "actions": np.asarray(sample["actions"], np.float32).reshape(self.H, 2),
            "dp": np.asarray(sample["dp"], np.float32).reshape(self.H, 3),
            "dr": np.asarray(sample["dr"], np.float32).reshape(self.H, 3),
            "bump": np.asarray(sample["bump"], np.float32).reshape(self.H),
            "positions": np.asarray(sample.get("positions", np.zeros((self.H, 3))), np.float32).reshape(self.H, 3),
            "episode": np.int32(sample.get("episode", 0)),
            "stamp": np.float64(sample.get("stamp", 0.0)),
        }
        for k, d in (("state", self.S), ("actions", 2), ("dp", 3), ("dr", 3), ("bump", 1)):
            self._stats[k].add(rec[k], d)
        self._buf.append(rec)
        if len(self._buf) >= self.shard_size:
            self.flush()

    def _write_index(self) -> None:
        tmp_index = self.root / ".index.json.tmp"
        tmp_index.write_text(json.dumps(self.index, indent=1))
        os.replace(tmp_index, self.root / "index.json")

    def flush(self) -> None:
        if not self._buf:
            return
        name = f"shard_{len(self.index['shards']):05d}"
        tmp = self.root / f".{name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        for k in ("rgb", "depth_mm", *SAMPLE_FIELDS, "episode", "stamp"):
            np.save(tmp / f"{k}.npy", np.stack([r[k] for r in self._buf]))
        os.replace(tmp, self.root / name)
        eps = self.index["episodes"]
        for r in self._buf:
            eps[str(int(r["episode"]))] = eps.get(str(int(r["episode"])), 0) + 1
        self.index["shards"].append({"dir": name, "count": len(self._buf)})
        self.index["count"] += len(self._buf)
        self.index["stats"] = {k: v.result() for k, v in self._stats.items()}
        self._buf = []
        self._write_index()

    def close(self) -> dict:
        if not self._closed:
            self.flush()
            # always: metadata set since the last flush, and an empty data set, are kept too
            self._write_index()
            self._closed = True
        return self.index

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ShardDataset(torch.utils.data.Dataset):
    """Map-style view of a data set folder; yields dicts of tensors.

    Keys: ``image`` (4, h, w) float normalised RGB-D, ``state`` (S,),
    ``actions`` (H, 2), ``dp`` (H, 3), ``dr`` (H, 3), ``bump`` (H,),
    ``positions`` (H, 3), ``episode`` and ``index`` (int64 scalars). Shards
    are memory-mapped lazily (per process, so DataLoader workers each open
    their own), so memory use does not grow with the data set.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        indices: Sequence[int] | np.ndarray | None = None,
        normalization: Normalization | None = None,
        augment: PhotometricAugment | None = None,
    ):
        self.root = Path(root)
        self.info = json.loads((self.root / "index.json").read_text())
        if self.info.get("format") != FORMAT:
            raise ValueError(f"{self.root} is not a {FORMAT} data set")
        counts = np.array([s["count"] for s in self.info["shards"]], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)])
        total = int(self._starts[-1])
        self.indices = np.arange(total) if indices is None else np.asarray(indices, dtype=np.int64)
        if len(self.indices) and (self.indices.min() < 0 or self.indices.max() >= total):
            raise IndexError("indices out of range")
        self.normalization = normalization or self.default_normalization()
        self.augment = augment  # colour jitter of every sample read (training sets), None: off
        self.epoch = 0  # what the augmentation draws depend on (set_epoch)
        self._maps: dict[int, dict[str, np.ndarray]] = {}
        self._pid: int | None = None

    @property
    def camera(self) -> CameraModel:
        return camera_from_dict(self.info["camera"])

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.info["image_width"]), int(self.info["image_height"])

    def default_normalization(self) -> Normalization:
        stats = self.info.get("stats") or {}
        if all(stats.get(k, {}).get("count") for k in STAT_FIELDS):
            return Normalization.from_stats(stats, depth_max=self.info["depth_max"])
        return Normalization(depth_max=self.info["depth_max"])

    def all_episodes(self) -> np.ndarray:
        """Episode id of every sample in the folder (small arrays, loaded eagerly)."""
        return np.concatenate(
            [np.load(self.root / s["dir"] / "episode.npy") for s in self.info["shards"]] or [np.zeros(0, np.int32)]
        )

    def episodes(self) -> np.ndarray:
        """Episode id of each sample of this view."""
        return self.all_episodes()[self.indices]

    def subset(self, indices: Sequence[int] | np.ndarray) -> ShardDataset:
        """A view of some of this view's samples (indices relative to this view)."""
        return ShardDataset(
            self.root,
            indices=self.indices[np.asarray(indices, dtype=np.int64)],
            normalization=self.normalization,
            augment=self.augment,
        )

    def with_augment(self, augment: PhotometricAugment | None) -> ShardDataset:
        """The same samples, read with ``augment`` (None: without)."""
        return ShardDataset(self.root, indices=self.indices, normalization=self.normalization, augment=augment)

    def set_epoch(self, epoch: int) -> None:
        """Training calls this before each epoch: the augmentation draws anew every epoch."""
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        # Workers started by spawn get a pickled copy: send paths, not memory maps
        # (a pickled memmap would carry its whole shard).
        st = self.__dict__.copy()
        st["_maps"], st["_pid"] = {}, None
        return st

    def _shard(self, k: int) -> dict[str, np.ndarray]:
        if self._pid != os.getpid():  # forked worker: do not share file handles
            self._maps = {}
            self._pid = os.getpid()
        m = self._maps.get(k)
        if m is None:
            d = self.root / self.info["shards"][k]["dir"]
            m = {f: np.load(d / f"{f}.npy", mmap_mode="r") for f in ("rgb", "depth_mm", *SAMPLE_FIELDS, "episode")}
            self._maps[k] = m
        return m

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        g = int(self.indices[i])
        k = int(np.searchsorted(self._starts, g, side="right") - 1)
        j = g - int(self._starts[k])
        m = self._shard(k)
        rgb = np.array(m["rgb"][j])
        if self.augment is not None:
            rgb = self.augment(rgb, epoch=self.epoch, index=g)
        out = {"image": rgbd_to_tensor(rgb, np.array(m["depth_mm"][j]), norm=self.normalization)}
        for f in SAMPLE_FIELDS:
            out[f] = torch.from_numpy(np.array(m[f][j], dtype=np.float32))
        out["episode"] = torch.tensor(int(m["episode"][j]))
        out["index"] = torch.tensor(g)
        return out


def split_indices(
    episodes: np.ndarray,
    *,
    test_episodes: Sequence[int] = (),
    val_fraction: float = 0.2,
    block: int = 30,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """The paper's split: whole held-out episode(s) as test, the rest 8:2 train/val.

    Train/val is drawn by blocks of ``block`` consecutive samples of one
    episode rather than by sample: neighbouring samples share most of their
    3 s future, so a per-sample split would leak val into train.
    """
    episodes = np.asarray(episodes)
    idx = np.arange(len(episodes))
    is_test = np.isin(episodes, np.asarray(list(test_episodes), dtype=episodes.dtype))
    rest = idx[~is_test]
    # Block id: consecutive runs of one episode cut every `block` samples.
    blocks = []
    start = 0
    for i in range(1, len(rest) + 1):
        if i == len(rest) or episodes[rest[i]] != episodes[rest[start]] or i - start >= block:
            blocks.append(rest[start:i])
            start = i
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(blocks))
    n_val = int(round(val_fraction * len(blocks)))
    val_blocks = set(order[:n_val].tolist())
    val = [b for i, b in enumerate(blocks) if i in val_blocks]
    train = [b for i, b in enumerate(blocks) if i not in val_blocks]
    cat = lambda bs: np.sort(np.concatenate(bs)) if bs else np.zeros(0, np.int64)  # noqa: E731
    return {"train": cat(train), "val": cat(val), "test": idx[is_test]}


def estimate_normalization(
    dataset, *, max_samples: int = 2048, depth_max: float = 10.0, seed: int = 0
) -> Normalization:
    """Normalisation statistics from (a random subset of) any dataset of sample dicts."""
    n = len(dataset)
    rng = np.random.default_rng(seed)
    pick = rng.choice(n, size=min(n, max_samples), replace=False) if n > max_samples else np.arange(n)
    acc = {k: _Running() for k in STAT_FIELDS}
    for i in pick:
        s = dataset[int(i)]
        for k, d in (("state", None), ("actions", 2), ("dp", 3), ("dr", 3), ("bump", 1)):
            x = np.asarray(s[k])
            acc[k].add(x, d or x.shape[-1])
    return Normalization.from_stats({k: v.result() for k, v in acc.items()}, depth_max=depth_max)
