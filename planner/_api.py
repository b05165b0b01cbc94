"""planner's public API: load a model, plan one step, predict a command sequence.

A thin, typed façade over the functions the agent itself plans with
(:func:`planner.planning.plan_step`, ``model.prepare_image``,
:func:`planner.labels.make_state`, :func:`planner.models.load_model`), so a
plan made here is the plan the robot would make from the same inputs::

    import planner

    model = planner.load_model("crop_lstm")          # a shipped name, a .pt path, or "bicycle"
    frame = planner.load_frame()                     # the shipped sample (planner/samples/frame.npz)
    plan = planner.plan(model, rgb=frame.rgb, depth=frame.depth, state=frame.state,
                        goal=frame.goal, samples=256, seed=0)
    plan.commands                                    # (H, 2) speed m/s, steering rad: the chosen sequence
    plan.trajectories.positions                      # (K, H, 3) every sample's predicted path, base_link
    plan.costs, plan.total                           # (K, 4) Eq. 4 sub-costs (plan.cost_names), (K,) their sum

Inputs and outputs are frozen dataclasses of read-only numpy arrays in SI
units; every argument after the model is keyword-only; a bad input raises
ValueError naming the value. Frames: base_link of the robot now (x forward,
y left, z up) for goals and predictions; the camera's native image for rgb
and depth. docs/API.md has the whole surface and the examples.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike

from .cli_args import one_line
from .cost import COST_NAMES, CostWeights
from .geometry import CameraModel, camera_from_dict
from .labels import STATE_NAMES, make_state
from .planning import plan_step, torch_threads
from .sampler import MPPI, RandomShooting, SamplerConfig, make_sampler
from .shipped import samples_dir, weights_dir

__all__ = ["RobotState", "Frame", "Trajectories", "Plan", "model_names", "load_model", "load_frame", "plan", "predict"]

BICYCLE = "bicycle"  # the terrain-blind kinematic floor: needs no weights and no image


# --- inputs -------------------------------------------------------------------------------------


def _vector(value: ArrayLike, n: int, what: str) -> np.ndarray:
    """``value`` as a read-only float64 (n,) array of finite numbers, or ValueError naming it."""
    try:
        a = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != (n,) or not np.isfinite(a).all():
        raise ValueError(f"{what} must be {n} finite numbers, got {value!r}")
    a.setflags(write=False)
    return a


def _frozen(a: np.ndarray | torch.Tensor) -> np.ndarray:
    """A read-only copy: a frozen dataclass whose arrays could still be written is not frozen."""
    out = np.array(a.detach().cpu().numpy() if torch.is_tensor(a) else a)
    out.setflags(write=False)
    return out


@dataclasses.dataclass(frozen=True, kw_only=True)
class RobotState:
    """What the model knows of the robot besides the image: its twist and attitude (the VIO reading).

    ``vector()`` is the model's s_t (:data:`planner.labels.STATE_NAMES`), built by
    :func:`planner.labels.make_state` exactly as in training and on the robot.
    """

    linear_velocity: np.ndarray  # (3,) m/s in base_link
    angular_velocity: np.ndarray  # (3,) rad/s in base_link
    orientation: np.ndarray = dataclasses.field(  # (4,) x y z w, base_link in odom (roll and pitch reach s_t)
        default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0])
    )

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: the validated arrays replace the given values once, here
        set_(self, "linear_velocity", _vector(self.linear_velocity, 3, "linear_velocity"))
        set_(self, "angular_velocity", _vector(self.angular_velocity, 3, "angular_velocity"))
        q = _vector(self.orientation, 4, "orientation (quaternion x, y, z, w)")
        if not np.linalg.norm(q) > 1e-9:
            raise ValueError(f"orientation must be a non-zero quaternion (x, y, z, w), got {self.orientation!r}")
        set_(self, "orientation", q)

    def vector(self) -> np.ndarray:
        """s_t, (8,) float32."""
        return make_state(
            linear_velocity=self.linear_velocity, angular_velocity=self.angular_velocity, quat=self.orientation
        )


@dataclasses.dataclass(frozen=True, kw_only=True)
class Frame:
    """One observation to plan from: an RGB-D image, the robot's state, a goal and the camera."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 = no return
    state: RobotState
    goal: np.ndarray  # (3,) m in base_link now
    camera: CameraModel  # the camera that took rgb and depth (intrinsics, pose in base_link)
    stamp: float = 0.0  # s, the driver's clock
    info: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # where it came from (world, pose, ...)


# --- outputs ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class Trajectories:
    """K command sequences and the model's prediction of each, in base_link at plan time."""

    commands: np.ndarray  # (K, H, 2) speed m/s, steering rad; step h held dt seconds
    positions: np.ndarray  # (K, H, 3) m, P_h
    rpy: np.ndarray  # (K, H, 3) rad, roll pitch yaw of R_h
    bumpiness: np.ndarray  # (K, H) (m/s^2)^2, predicted variance of the z acceleration
    dt: float  # s per step

    @property
    def num_samples(self) -> int:
        return int(self.commands.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.commands.shape[1])


@dataclasses.dataclass(frozen=True, kw_only=True)
class Plan:
    """One planning step (Algorithm 2 lines 3-5): every sample, its costs, and the chosen one."""

    trajectories: Trajectories  # all K samples
    costs: np.ndarray  # (K, 4) weighted sub-costs in ``cost_names`` order
    total: np.ndarray  # (K,) J, the row sums
    chosen: int  # argmin of total
    goal: np.ndarray  # (3,) m, base_link at plan time
    cost_names: tuple[str, ...] = COST_NAMES
    latency: float = 0.0  # s, from the call to the chosen sequence, inference included
    timings: Mapping[str, float] = dataclasses.field(default_factory=dict)  # s: sample, encode, rollout, cost

    @property
    def commands(self) -> np.ndarray:
        """(H, 2) the chosen sequence to execute: speed m/s, steering rad, each step held dt."""
        return self.trajectories.commands[self.chosen]

    @property
    def trajectory(self) -> np.ndarray:
        """(H, 3) m, the chosen sequence's predicted positions."""
        return self.trajectories.positions[self.chosen]

    @property
    def samples_used(self) -> int:
        """K, the number of sequences sampled and costed."""
        return self.trajectories.num_samples

    def cheapest(self, n: int | None = None) -> np.ndarray:
        """Indices of the ``n`` cheapest samples (all when None), cheapest first; the chosen one leads."""
        order = np.argsort(np.where(np.isfinite(self.total), self.total, np.inf), kind="stable")
        return order if n is None else order[: max(0, int(n))]


# --- models -------------------------------------------------------------------------------------


def model_names() -> tuple[str, ...]:
    """Names :func:`load_model` takes besides paths: the shipped weights' files and ``bicycle``."""
    shipped = sorted(p.name[:-3] for p in weights_dir().iterdir() if p.name.endswith(".pt"))
    return (*shipped, BICYCLE)


def load_model(name_or_path: str | os.PathLike, *, device: str | torch.device = "cpu") -> Any:
    """A dynamics model in eval mode, by shipped name (:func:`model_names`), ``.pt`` path or ``bicycle``.

    Shipped names are ``planner/weights/NAME.pt``; a path is any file written by
    ``cropnav train`` (:func:`planner.models.save_model`). ``bicycle`` is the
    terrain-blind kinematic bicycle (the simulator car's wheelbase). Raises
    ValueError for an unknown name or a file that is no model,
    FileNotFoundError for a path that does not exist.
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"unknown device {device!r} ({one_line(exc)})") from None
    spec = os.fspath(name_or_path)
    if spec == BICYCLE:
        from .bicycle import KinematicBicycle

        return KinematicBicycle().eval().to(dev)
    path = Path(spec)
    # the rule robot_agent.navigation.weights_path applies: a thing that looks like a path is one
    if not (path.suffix == ".pt" or path.exists() or os.sep in spec or "/" in spec):
        names = model_names()
        if spec not in names:
            from .models import MODELS

            hint = (
                f"no shipped weights for {spec!r}: train it (cropnav train --model {spec}) and pass the file"
                if spec in MODELS
                else f"unknown model {spec!r}"
            )
            raise ValueError(f"{hint}; names: {', '.join(names)} (or a .pt path)")
        return _load_file(weights_dir() / f"{spec}.pt", dev)
    if not path.is_file():
        raise FileNotFoundError(f"no model file {path} (train one with `cropnav train`, or pass a path)")
    return _load_file(path, dev)


def _load_file(path: Path, device: torch.device) -> Any:
    from .models import load_model as load_file

    try:
        return load_file(path, map_location=device)
    except Exception as exc:  # noqa: BLE001 - any failure to load is the file's
        raise ValueError(f"{path} is not a cropnav model file ({one_line(exc)})") from exc


# --- the sample frame ---------------------------------------------------------------------------


def load_frame(path: str | os.PathLike | None = None) -> Frame:
    """A :class:`Frame` from an npz written by ``examples/make_sample_frame.py``; by default the
    shipped one (``planner/samples/frame.npz``: world 1000, 2 s into a straight drive, a goal 15 m
    along the path; planner/samples/README.md)."""
    if path is None:
        return _read_frame(samples_dir() / "frame.npz")
    return _read_frame(Path(path))


def _read_frame(path: Path) -> Frame:
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    need = ("rgb", "depth_mm", "linear_velocity", "angular_velocity", "orientation", "goal", "camera")
    missing = [k for k in need if k not in d]
    if missing:
        raise ValueError(f"{path} is no sample frame: it lacks {', '.join(missing)}")
    depth = d["depth_mm"].astype(np.float32) / 1000.0  # stored as the wire's 16UC1 mm; 0 stays "no return"
    rgb = np.ascontiguousarray(d["rgb"])
    for a in (rgb, depth):
        a.setflags(write=False)
    info = {k: (v.item() if v.ndim == 0 else _frozen(v)) for k, v in d.items() if k not in need}
    return Frame(
        rgb=rgb,
        depth=depth,
        goal=_vector(d["goal"], 3, "goal"),
        state=RobotState(
            linear_velocity=d["linear_velocity"], angular_velocity=d["angular_velocity"], orientation=d["orientation"]
        ),
        camera=camera_from_dict(json.loads(str(d["camera"]))),
        stamp=float(info.pop("stamp", 0.0)),
        info=info,
    )


# --- checking inputs ----------------------------------------------------------------------------


def _model_name(model: Any) -> str:
    return str(getattr(model, "name", type(model).__name__))


def _check_on_cpu(model: Any) -> None:
    # plan_step keeps the state, the samples and the cost on the CPU (the robot's path)
    tensors = [*model.parameters(), *model.buffers()] if isinstance(model, torch.nn.Module) else []
    devices = {t.device.type for t in tensors} - {"cpu"}
    if devices:
        raise ValueError(
            f"plan and predict run on the CPU; the model is on {', '.join(sorted(devices))}: load it with device='cpu'"
        )


def _model_image(model: Any, rgb: ArrayLike | None, depth: ArrayLike | None) -> torch.Tensor | None:
    """The model input from a native frame, by the model's own ``prepare_image`` (as on the robot)."""
    needs = bool(getattr(model, "needs_image", True))
    if rgb is None or depth is None:
        if needs:
            raise ValueError(
                f"model {_model_name(model)!r} needs rgb and depth (got "
                f"rgb={'None' if rgb is None else 'an array'}, "
                f"depth={'None' if depth is None else 'an array'})"
            )
        return None
    # torch.from_numpy (in prepare_image) warns on read-only arrays, such as a Frame's: copy those
    rgb_a, depth_a = (np.array(x) if not np.asarray(x).flags.writeable else np.asarray(x) for x in (rgb, depth))
    if rgb_a.ndim != 3 or rgb_a.shape[2] != 3 or rgb_a.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got shape {rgb_a.shape} {rgb_a.dtype}")
    if depth_a.shape != rgb_a.shape[:2]:
        raise ValueError(f"depth must be (H, W) = {rgb_a.shape[:2]} like rgb, got shape {depth_a.shape}")
    if not np.issubdtype(depth_a.dtype, np.floating):
        raise ValueError(f"depth must be float metres, got {depth_a.dtype} (millimetres? divide by 1000)")
    if not needs:
        return None
    cam, cfg = getattr(model, "camera", None), getattr(model, "config", None)
    sizes = []
    if cam is not None:
        sizes.append((int(cam.height), int(cam.width)))  # the native camera the model was trained with
    if cfg is not None and hasattr(cfg, "image_height"):
        sizes.append((int(cfg.image_height), int(cfg.image_width)))  # already at model resolution
    if sizes and rgb_a.shape[:2] not in sizes:
        allowed = " or ".join(f"{h}x{w}" for h, w in sizes)
        raise ValueError(
            f"rgb and depth are {rgb_a.shape[0]}x{rgb_a.shape[1]} (HxW); model {_model_name(model)!r} takes {allowed}"
        )
    return model.prepare_image(rgb_a, depth_a)


def _state_vector(model: Any, state: RobotState | ArrayLike) -> np.ndarray:
    if isinstance(state, RobotState):
        return state.vector()
    cfg = getattr(model, "config", None)
    n = int(getattr(cfg, "state_dim", len(STATE_NAMES)))
    return _vector(state, n, f"state (a RobotState, or s_t: {', '.join(STATE_NAMES)})").astype(np.float32)


def _goal(goal: ArrayLike) -> np.ndarray:
    try:
        g = np.array(goal, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        g = None
    if g is not None and g.shape == (2,) and np.isfinite(g).all():
        goal = [*g, 0.0]  # a point on the ground plane of base_link
    return _vector(goal, 3, "goal (x, y[, z] m in base_link)")


def _positive_int(value: Any, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{what} must be a whole number >= 1, got {value!r}")
    return int(value)


def _trajectories(
    *, commands: torch.Tensor, positions: torch.Tensor, rpy: torch.Tensor, bump: torch.Tensor, dt: float
) -> Trajectories:
    return Trajectories(
        commands=_frozen(commands),
        positions=_frozen(positions),
        rpy=_frozen(rpy),
        bumpiness=_frozen(bump),
        dt=float(dt),
    )


# --- planning and predicting --------------------------------------------------------------------


def plan(
    model: Any,
    *,
    rgb: ArrayLike | None = None,
    depth: ArrayLike | None = None,
    state: RobotState | ArrayLike,
    goal: ArrayLike,
    samples: int | None = None,
    horizon: int | None = None,
    sampler: str | RandomShooting | MPPI = "mppi",
    seed: int | None = None,
    weights: CostWeights | None = None,
) -> Plan:
    """One planning step: sample K command sequences, predict all of them from one encoded
    image, cost them (Eq. 4), choose the cheapest. What the robot's navigation planner runs
    (:func:`planner.planning.plan_step`).

    ``model``: from :func:`load_model` (or anything with ``encode``/``rollout``).
    ``rgb`` (H, W, 3) uint8 and ``depth`` (H, W) float metres: the camera's native frame
    (or one already at the model's input size); a model without ``needs_image`` (the bicycle)
    takes None. ``state``: a :class:`RobotState` or the model's s_t vector. ``goal``: (3,) or
    (2,) metres in base_link now. ``samples`` K (1024) and ``horizon`` H (10 steps of 0.3 s),
    ``sampler`` ``"mppi"`` or ``"random"`` (one step of either is random shooting; a sampler
    object made with :func:`planner.make_sampler` keeps MPPI's mean between calls, and its own
    config sets K, H, the speed and steering limits), ``seed`` (0) for the sampler's
    generator: the same seed gives the same plan. ``weights``: the cost weights
    (:class:`planner.CostWeights`, the navigation defaults).
    """
    _check_on_cpu(model)
    image = _model_image(model, rgb, depth)
    s = _state_vector(model, state)
    g = _goal(goal)
    if isinstance(sampler, (RandomShooting, MPPI)):
        given = [n for n, v in (("samples", samples), ("horizon", horizon), ("seed", seed)) if v is not None]
        if given:
            raise ValueError(
                f"{', '.join(given)} come from the sampler object passed; leave them out (or pass the sampler's name)"
            )
        smp = sampler
    else:
        kw = {}
        if samples is not None:
            kw["num_samples"] = _positive_int(samples, "samples")
        if horizon is not None:
            kw["horizon"] = _positive_int(horizon, "horizon")
        smp = make_sampler(str(sampler), SamplerConfig(**kw), seed=0 if seed is None else int(seed))
    out = plan_step(
        model, image=image, state=s, goal=g, sampler=smp, weights=CostWeights() if weights is None else weights
    )
    trajectories = _trajectories(commands=out.commands, positions=out.positions, rpy=out.rpy, bump=out.bump, dt=out.dt)
    return Plan(
        trajectories=trajectories,
        costs=_frozen(out.costs),
        total=_frozen(out.total),
        chosen=int(out.chosen),
        goal=_frozen(out.goal),
        cost_names=tuple(out.cost_names),
        latency=float(out.latency),
        timings=dict(out.timings),
    )


def predict(
    model: Any,
    *,
    rgb: ArrayLike | None = None,
    depth: ArrayLike | None = None,
    state: RobotState | ArrayLike,
    commands: ArrayLike,
) -> Trajectories:
    """The model's prediction of given command sequences, from one frame: encode the image once
    and roll out all K in one batch, by the planner's inference path (``plan_rollout``), so a
    sequence predicted here is predicted as :func:`plan` predicts it.

    ``commands``: (H, 2) or (K, H, 2), speed m/s and steering rad, each step held for the
    model's step (``model.config.dt``, 0.3 s). Other arguments as in :func:`plan`.
    """
    _check_on_cpu(model)
    image = _model_image(model, rgb, depth)
    s = torch.from_numpy(_state_vector(model, state)).reshape(1, -1)
    try:
        a = np.array(commands, dtype=np.float32)
    except (TypeError, ValueError):
        a = None
    if a is not None and a.ndim == 2:
        a = a[None]
    if a is None or a.ndim != 3 or a.shape[2] != 2 or 0 in a.shape or not np.isfinite(a).all():
        shape = "?" if a is None else a.shape
        raise ValueError(f"commands must be (H, 2) or (K, H, 2) finite (speed, steering), got shape {shape}")
    actions = torch.from_numpy(a)
    with torch.inference_mode():
        with torch_threads(1):  # as plan_step: the encoder of one image runs on one thread
            encoding = model.encode(image, s)
        roll = getattr(model, "plan_rollout", None) or model.rollout
        pred = roll(encoding, actions)
        rpy = pred.rpy()
    dt = float(getattr(getattr(model, "config", None), "dt", 0.3))
    return _trajectories(commands=actions, positions=pred.positions, rpy=rpy, bump=pred.bump, dt=dt)
