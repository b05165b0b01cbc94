"""'Predict here' in the replay: a dynamics model run on one logged frame, beside what happened.

The page names a model by its id from :class:`ModelStore` (the shipped
weights, files given with ``--model``, *.pt files in the log folder; nothing
else is loaded) and asks for command sequences: the one the log says was
applied, typed ones, and random samples held like the planner's.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cropnav.planner.shipped import weights_dir
from cropnav.robot_agent.wire import decode_color, decode_depth

from .logs import LogSession
from .overlay import project_trajectories
from .replay_view import Replay, rounded

__all__ = ["PredictBody", "ModelStore", "predict_at", "typed_sequences", "logged_commands", "MAX_SAMPLES"]

MAX_SAMPLES = 1024
SHIPPED_MODELS = ("crop_lstm", "badgr_modified")
WEIGHTS_DIR = weights_dir()


class PredictBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    t: float = Field(allow_inf_nan=False)
    model: str = Field(min_length=1, max_length=200)
    commands: list[list[float]] | list[list[list[float]]] | None = Field(default=None, max_length=64)
    samples: int = Field(default=0, ge=0, le=MAX_SAMPLES)
    logged: bool = True  # include the command sequence the log says was applied
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    max_speed: float = Field(default=2.0, gt=0, le=5.0, allow_inf_nan=False)
    max_steering: float = Field(default=0.4, gt=0, le=1.0, allow_inf_nan=False)


class ModelStore:
    """The models 'predict here' may run: the shipped ones (planner/weights/),
    files given with --model, and *.pt files in the log folder. The page names
    one by its id; nothing else is ever loaded."""

    def __init__(
        self, *, extra: list[str | os.PathLike] = (), folders: list[Path] = (), weights_dir: Path = WEIGHTS_DIR
    ):
        self.weights_dir = Path(weights_dir)
        given = [Path(p).resolve() for p in extra]
        self.extra = [p for p in given if not p.is_dir()]
        self.folders = [Path(f) for f in folders] + [p for p in given if p.is_dir()]
        self._cache: dict[str, tuple[float, Any]] = {}
        self.lock = threading.Lock()

    def entries(self) -> list[dict[str, Any]]:
        out = []
        for name in SHIPPED_MODELS:
            p = self.weights_dir / f"{name}.pt"
            out.append({"id": name, "label": f"{name} (shipped)", "path": str(p), "available": p.is_file()})
        seen = {str(self.weights_dir / f"{n}.pt") for n in SHIPPED_MODELS}
        files = list(self.extra)
        for folder in self.folders:
            with contextlib.suppress(OSError):
                files.extend(sorted(folder.rglob("*.pt")))
        for p in files:
            if str(p) in seen:
                continue
            seen.add(str(p))
            out.append({"id": str(p), "label": f"{p.parent.name}/{p.name}", "path": str(p), "available": p.is_file()})
        return out

    def load(self, model_id: str) -> Any:
        entry = next((e for e in self.entries() if e["id"] == model_id), None)
        if entry is None:
            raise LookupError(f"unknown model {model_id!r}: choose one of /api/replay/models")
        if not entry["available"]:
            raise LookupError(f"model {model_id!r} has no weights file yet ({entry['path']})")
        path = entry["path"]
        mtime = os.stat(path).st_mtime
        with self.lock:
            cached = self._cache.get(path)
            if cached is not None and cached[0] == mtime:
                return cached[1]
            try:
                model = load_model_or_checkpoint(path)
            except Exception as exc:  # noqa: BLE001
                raise LookupError(f"cannot load model {entry['label']}: {type(exc).__name__}: {exc}") from None
            self._cache[path] = (mtime, model)
            return model


def load_model_or_checkpoint(path: str) -> Any:
    """A model file (planner.models.save_model) or a training checkpoint
    (planner.train.save_checkpoint: the model under "model"), in eval mode."""
    import torch

    from cropnav.planner.models import model_from_dict

    d = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(d, dict) and d.get("format") != "cropnav-model" and isinstance(d.get("model"), dict):
        d = d["model"]
    return model_from_dict(d).eval()


def predict_at(replay: Replay, model: Any, body: PredictBody) -> dict[str, Any]:
    """``model``'s predictions at the logged frame at or before ``body.t``: the logged, typed and sampled
    command sequences rolled out from that frame and state, beside the path and bumpiness that followed."""
    import torch

    from cropnav.planner.labels import make_state

    s = replay.session
    if not (s.start_time - 1e-6 <= body.t <= s.end_time + 1e-6):
        raise ValueError(f"t = {body.t:.3f} is outside the log ({s.start_time:.3f} .. {s.end_time:.3f})")
    fi = s.index_at("color", body.t)
    if fi < 0:
        raise ValueError("no camera frame at or before that time")
    t_frame = s.frame_time(fi)
    di = s.index_at("depth", t_frame)
    if di < 0:
        raise ValueError("no depth image at that time: the models need RGB-D")
    pose = s.pose_at(t_frame)
    if pose is None:
        raise ValueError("no odometry at that time: the models need the robot's state")
    cam = replay.camera_at(t_frame)
    if cam is None:
        raise ValueError("no camera model (camera_info + tf_static) in the log")
    rgb = decode_color(s.decode("color", fi))
    depth = decode_depth(s.decode("depth", di))
    odom = pose[2]
    lin, ang, q = odom.twist.twist.linear, odom.twist.twist.angular, odom.pose.pose.orientation
    state = make_state(
        linear_velocity=np.array([lin.x, lin.y, lin.z]),
        angular_velocity=np.array([ang.x, ang.y, ang.z]),
        quat=np.array([q.x, q.y, q.z, q.w]),
    )
    H = int(model.config.horizon)
    dt = float(model.config.dt)
    seqs, sources = [], []
    if body.logged:
        logged = logged_commands(s, t_frame, dt, H)
        if logged is not None:
            seqs.append(logged)
            sources.append("logged")
    for seq in typed_sequences(body.commands, H):
        seqs.append(seq)
        sources.append("typed")
    if body.samples:
        rng = np.random.default_rng(body.seed)
        hold = rng.integers(1, 5, size=(body.samples, H))
        for k in range(body.samples):
            speed = rng.uniform(0.5 if body.max_speed > 0.5 else 0.0, body.max_speed, H)
            steer = rng.uniform(-body.max_steering, body.max_steering, H)
            # hold each value a random number of steps, as the sampler does
            out = np.empty((H, 2))
            h = 0
            while h < H:
                n = int(hold[k, h])
                out[h : h + n] = (speed[h], steer[h])
                h += n
            seqs.append(out)
            sources.append("sampled")
    if not seqs:
        raise ValueError("no command sequences: type some, ask for samples, or keep 'logged'")
    actions = torch.tensor(np.stack(seqs), dtype=torch.float32)
    t0 = time.perf_counter()
    with torch.no_grad():
        image = model.prepare_image(rgb, depth)
        st = torch.tensor(state, dtype=torch.float32)[None].to(image.device)
        enc = model.encode(image, st)
        pred = model.rollout(enc, actions.to(image.device))
    latency = time.perf_counter() - t0
    P = pred.positions.cpu().numpy().astype(np.float64)  # (K, H, 3) base_link at t_frame
    bump = pred.bump.cpu().numpy().astype(np.float64)
    actual, valid = s.future_at_steps(t_frame, dt, H)
    _, bump_actual = s.actual_bumpiness(t_frame, dt, H)
    K = P.shape[0]
    ade = np.full(K, np.nan)
    fde = np.full(K, np.nan)
    if valid.any():
        d = np.linalg.norm(P[:, valid, :2] - actual[None, valid, :2], axis=2)
        ade, fde = d.mean(axis=1), d[:, -1]
    polylines = project_trajectories(cam, P).runs()
    best = int(np.nanargmin(ade)) if np.isfinite(ade).any() else -1
    return {
        "t": body.t,
        "t_frame": t_frame,
        "index": fi,
        "model": getattr(model, "name", "model"),
        "K": K,
        "H": H,
        "dt": dt,
        "latency": round(latency, 4),
        "sources": sources,
        "commands": np.round(actions.numpy(), 3).tolist(),
        "positions": np.round(P, 3).tolist(),
        "bump": np.round(bump, 4).tolist(),
        "polylines": polylines,
        "ade": [rounded(x) for x in ade],
        "fde": [rounded(x) for x in fde],
        "best": best,
        "actual": {
            "positions": [[rounded(c, 3) for c in row] if v else None for row, v in zip(actual.tolist(), valid)],
            "steps": int(valid.sum()),
            "bump": [rounded(b) for b in bump_actual],
        },
    }


def logged_commands(s: LogSession, t: float, dt: float, H: int) -> np.ndarray | None:
    """The (H, 2) commands the log says were applied at t, t + dt, ...; None without them."""
    if not s.count("cmd"):
        return None
    out = np.zeros((H, 2))
    for h in range(H):
        i = s.index_at("cmd", t + dt * h)
        if i < 0:
            return None
        m = s.decode_cheap("cmd", i)
        out[h] = (m.drive.speed, m.drive.steering_angle)
    return out


def typed_sequences(commands: Any, H: int) -> list[np.ndarray]:
    """Typed commands: one sequence [[speed, steer], ...] or several; each padded
    to H by holding its last command (at most H are used)."""
    if not commands:
        return []
    if any(not isinstance(c, list) or not c for c in commands):
        raise ValueError(
            "each command is [speed m/s, steering rad], and a command sequence is a non-empty list of them"
        )
    nested = [isinstance(c[0], list) for c in commands]
    if any(nested) and not all(nested):
        raise ValueError("give one command sequence [[speed, steering], ...] or a list of them, not a mix")
    seqs = commands if nested[0] else [commands]
    if len(seqs) > 64:
        raise ValueError("at most 64 typed command sequences")
    out = []
    for si, seq in enumerate(seqs):
        if not seq:
            raise ValueError(f"command sequence {si} is empty")
        arr = np.asarray(seq, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError(f"command sequence {si}: each command is [speed m/s, steering rad]")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"command sequence {si}: commands must be finite")
        if np.any(np.abs(arr[:, 0]) > 5.0) or np.any(np.abs(arr[:, 1]) > 1.0):
            raise ValueError(f"command sequence {si}: speed must be within ±5 m/s and steering within ±1 rad")
        arr = arr[:H]
        if len(arr) < H:
            arr = np.concatenate([arr, np.repeat(arr[-1:], H - len(arr), axis=0)])
        out.append(arr)
    return out
