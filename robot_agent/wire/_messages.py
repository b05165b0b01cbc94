"""Builders and decoders for the messages of the wire interface.

Everything that turns driver readings, commands and plans into ROS 2 message
objects (and back into numpy) lives here, so the rest of the code never
assembles a Header by hand.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from typing import Any

import cv2
import numpy as np

from cropnav.planner.geometry import CameraModel, matrix_to_quat

from ..driver import CameraFrame, Command, ImuSample, Reading, VioPose
from ._topics import TOPICS, Topic
from ._types import msg_type

__all__ = [
    "BASE_FRAME",
    "agent_status_message",
    "ODOM_FRAME",
    "PlanView",
    "camera_info_message",
    "camera_model_from_info",
    "color_message",
    "decode_color",
    "decode_depth",
    "depth_message",
    "drive_message",
    "empty_request",
    "goal_request",
    "header",
    "imu_message",
    "odom_message",
    "plan_message",
    "plan_view",
    "reading_messages",
    "recording_request",
    "reset_request",
    "set_mode_request",
    "stamp",
    "stamp_seconds",
    "teleop_message",
    "tf_static_message",
]

ODOM_FRAME = "odom"
BASE_FRAME = "base_link"
DEPTH_SCALE = 1000.0  # 16UC1 depth is in millimetres, as the ROS depth convention says


def _m(typename: str) -> type:
    return msg_type(typename)


def stamp(t: float) -> Any:
    """A builtin_interfaces/Time for ``t`` seconds."""
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"a stamp must be finite and non-negative, got {t}")
    sec = int(t)
    nanosec = int(round((t - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return _m("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)


def stamp_seconds(time_msg: Any) -> float:
    return time_msg.sec + time_msg.nanosec * 1e-9


def header(t: float, frame_id: str) -> Any:
    return _m("std_msgs/msg/Header")(stamp=stamp(t), frame_id=frame_id)


def _vec3(v: Sequence[float]) -> Any:
    return _m("geometry_msgs/msg/Vector3")(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(v: Sequence[float]) -> Any:
    return _m("geometry_msgs/msg/Point")(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(q: Sequence[float]) -> Any:
    return _m("geometry_msgs/msg/Quaternion")(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


# --- camera -----------------------------------------------------------------


def color_message(frame: CameraFrame, *, frame_id: str, quality: int = 90) -> Any:
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return _m("sensor_msgs/msg/CompressedImage")(
        header=header(frame.stamp, frame_id), format="jpeg", data=np.frombuffer(jpeg.tobytes(), dtype=np.uint8)
    )


def decode_color(message: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a jpeg or png CompressedImage."""
    data = np.asarray(message.data, dtype=np.uint8)
    try:
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    except cv2.error:
        bgr = None
    if bgr is None:
        raise ValueError(f"could not decode a {message.format!r} CompressedImage")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def depth_message(frame: CameraFrame, *, frame_id: str) -> Any:
    depth = np.nan_to_num(frame.depth, nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.clip(np.round(depth * DEPTH_SCALE), 0, 65535).astype("<u2")
    h, w = mm.shape
    return _m("sensor_msgs/msg/Image")(
        header=header(frame.stamp, frame_id),
        height=h,
        width=w,
        encoding="16UC1",
        is_bigendian=0,
        step=w * 2,
        data=mm.reshape(-1).view(np.uint8),
    )


def decode_depth(message: Any) -> np.ndarray:
    """(H, W) float32 metres (0 = no return) from a 16UC1 (mm) or 32FC1 (m) Image."""
    data = np.asarray(message.data, dtype=np.uint8)
    h, w = message.height, message.width
    if message.encoding in ("16UC1", "mono16"):
        dtype = ">u2" if message.is_bigendian else "<u2"
        rows = data.reshape(h, message.step)[:, : w * 2]
        return np.ascontiguousarray(rows).view(dtype).reshape(h, w).astype(np.float32) / DEPTH_SCALE
    if message.encoding == "32FC1":
        dtype = ">f4" if message.is_bigendian else "<f4"
        rows = data.reshape(h, message.step)[:, : w * 4]
        return np.nan_to_num(np.ascontiguousarray(rows).view(dtype).reshape(h, w).astype(np.float32))
    raise ValueError(f"unsupported depth encoding {message.encoding!r}")


def camera_info_message(camera: CameraModel, t: float) -> Any:
    K = camera.K
    P = np.zeros((3, 4))
    P[:, :3] = K
    return _m("sensor_msgs/msg/CameraInfo")(
        header=header(t, camera.frame_id),
        height=camera.height,
        width=camera.width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=K.reshape(-1).astype(np.float64),
        r=np.eye(3).reshape(-1),
        p=P.reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=_m("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )


def tf_static_message(camera: CameraModel, t: float) -> Any:
    """The base_link -> camera optical frame transform, as tf_static carries it."""
    T = camera.T_base_camera
    transform = _m("geometry_msgs/msg/Transform")(
        translation=_vec3(T[:3, 3]), rotation=_quat(matrix_to_quat(T[:3, :3]))
    )
    stamped = _m("geometry_msgs/msg/TransformStamped")(
        header=header(t, BASE_FRAME), child_frame_id=camera.frame_id, transform=transform
    )
    return _m("tf2_msgs/msg/TFMessage")(transforms=[stamped])


def camera_model_from_info(info: Any, tf: Any) -> CameraModel:
    """Rebuild the CameraModel from a CameraInfo and the tf_static that places it."""
    from cropnav.planner.geometry import quat_to_matrix

    if not len(tf.transforms):
        raise ValueError("tf_static holds no transform: the camera cannot be placed")
    if len(info.k) != 9:
        raise ValueError(f"CameraInfo.k has {len(info.k)} values, not 9")
    tr = tf.transforms[0].transform
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(np.array([tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w]))
    T[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    k = np.asarray(info.k, dtype=np.float64)
    return CameraModel(
        width=int(info.width),
        height=int(info.height),
        fx=float(k[0]),
        fy=float(k[4]),
        cx=float(k[2]),
        cy=float(k[5]),
        T_base_camera=T,
        frame_id=info.header.frame_id,
    )


# --- proprioception -------------------------------------------------------------

_UNKNOWN_COV = np.array([-1.0] + [0.0] * 8)  # REP 145: -1 in [0] = no estimate


def imu_message(sample: ImuSample) -> Any:
    return _m("sensor_msgs/msg/Imu")(
        header=header(sample.stamp, BASE_FRAME),
        orientation=_quat((0.0, 0.0, 0.0, 1.0)),
        orientation_covariance=_UNKNOWN_COV.copy(),
        angular_velocity=_vec3(sample.angular_velocity),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vec3(sample.linear_acceleration),
        linear_acceleration_covariance=np.zeros(9),
    )


def odom_message(pose: VioPose) -> Any:
    pose_msg = _m("geometry_msgs/msg/Pose")(position=_point(pose.position), orientation=_quat(pose.orientation))
    twist = _m("geometry_msgs/msg/Twist")(linear=_vec3(pose.linear_velocity), angular=_vec3(pose.angular_velocity))
    return _m("nav_msgs/msg/Odometry")(
        header=header(pose.stamp, ODOM_FRAME),
        child_frame_id=BASE_FRAME,
        pose=_m("geometry_msgs/msg/PoseWithCovariance")(pose=pose_msg, covariance=np.zeros(36)),
        twist=_m("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=np.zeros(36)),
    )


def _drive(command: Command) -> Any:
    return _m("ackermann_msgs/msg/AckermannDrive")(
        steering_angle=float(command.steering),
        steering_angle_velocity=0.0,
        speed=float(command.speed),
        acceleration=0.0,
        jerk=0.0,
    )


def drive_message(command: Command, t: float) -> Any:
    return _m("ackermann_msgs/msg/AckermannDriveStamped")(header=header(t, BASE_FRAME), drive=_drive(command))


def teleop_message(*, seq: int, client: str, speed: float, steering: float, t: float) -> Any:
    return _m("cropnav_msgs/msg/TeleopCommand")(
        header=header(t, BASE_FRAME),
        seq=int(seq),
        client=str(client),
        drive=_drive(Command(speed=speed, steering=steering)),
    )


def agent_status_message(
    *,
    t: float,
    robot: str,
    mode: str,
    speed: float,
    position: Sequence[float] = (0.0, 0.0, 0.0),
    orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0),
    command: Command = Command(speed=0.0, steering=0.0),
    faults: Sequence[str] = (),
    recording: bool = False,
    episode: str = "",
    rejected_commands: int = 0,
    controller: str = "",
    goal: Sequence[float] | None = None,
    bumpiness: float = 0.0,
    plan_latency: float = 0.0,
    world_seed: int = 0,
    episodes: int = 0,
    camera_hz: float = 0.0,
    imu_hz: float = 0.0,
    tick_hz: float = 0.0,
    plan_age: float = 0.0,
) -> Any:
    """cropnav_msgs/AgentStatus (2 Hz): the agent's mode, pose (odom), last
    applied command, faults, recording and navigation state, and its health
    (sensor and tick rates, the plan's age). ``goal`` None means no goal
    (has_goal false)."""
    g = (0.0, 0.0, 0.0) if goal is None else goal
    return _m("cropnav_msgs/msg/AgentStatus")(
        header=header(t, ODOM_FRAME),
        robot=str(robot),
        mode=str(mode),
        speed=float(speed),
        pose=_m("geometry_msgs/msg/Pose")(position=_point(position), orientation=_quat(orientation)),
        last_command=_drive(command),
        faults=[str(f) for f in faults],
        recording=bool(recording),
        episode=str(episode),
        rejected_commands=int(rejected_commands) & 0xFFFFFFFF,
        controller=str(controller),
        has_goal=goal is not None,
        goal=_point(g),
        bumpiness=float(bumpiness),
        plan_latency=float(plan_latency),
        world_seed=int(world_seed) & 0xFFFFFFFF,
        episodes=int(episodes),
        camera_hz=float(camera_hz),
        imu_hz=float(imu_hz),
        tick_hz=float(tick_hz),
        plan_age=float(plan_age),
    )


def reading_messages(readings: Iterable[Reading], camera: CameraModel) -> list[tuple[Topic, Any]]:
    """The wire messages for a batch of driver readings, in order. A camera frame
    becomes color, depth and camera_info (and tf_static, so that every log and
    late subscriber can place the camera)."""
    out: list[tuple[Topic, Any]] = []
    for r in readings:
        if isinstance(r, CameraFrame):
            out.append((TOPICS.COLOR, color_message(r, frame_id=camera.frame_id)))
            out.append((TOPICS.DEPTH, depth_message(r, frame_id=camera.frame_id)))
            out.append((TOPICS.CAMERA_INFO, camera_info_message(camera, r.stamp)))
            out.append((TOPICS.TF_STATIC, tf_static_message(camera, r.stamp)))
        elif isinstance(r, ImuSample):
            out.append((TOPICS.IMU, imu_message(r)))
        elif isinstance(r, VioPose):
            out.append((TOPICS.ODOM, odom_message(r)))
        else:
            raise TypeError(f"not a driver reading: {type(r).__name__}")
    return out


# --- requests -----------------------------------------------------------------


def set_mode_request(mode: str, *, client: str = "") -> Any:
    return _m("cropnav_msgs/msg/SetMode")(mode=mode, client=client)


def empty_request() -> Any:
    return _m("std_msgs/msg/Empty")()


def goal_request(x: float, y: float, z: float = 0.0, *, frame_id: str = ODOM_FRAME, t: float = 0.0) -> Any:
    return _m("geometry_msgs/msg/PointStamped")(header=header(t, frame_id), point=_point((x, y, z)))


def reset_request(world_seed: int | None = None) -> Any:
    return _m("cropnav_msgs/msg/Reset")(use_seed=world_seed is not None, world_seed=int(world_seed or 0))


def recording_request(start: bool, *, label: str = "") -> Any:
    return _m("cropnav_msgs/msg/Recording")(start=bool(start), label=label)


# --- plans --------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class PlanView:
    """A Plan message's arrays in their shapes."""

    stamp: float
    model: str
    dt: float
    positions: np.ndarray  # (K, H, 3)
    orientations: np.ndarray  # (K, H, 3)
    bumpiness: np.ndarray  # (K, H)
    commands: np.ndarray  # (K, H, 2)
    cost_names: tuple[str, ...]
    costs: np.ndarray  # (K, C)
    total_cost: np.ndarray  # (K,)
    chosen: int
    goal: np.ndarray  # (3,)
    latency: float
    samples_used: int = 0  # K rolled out by the planner (0: a log from before the field)


def plan_message(
    *,
    t: float,
    model: str,
    dt: float,
    positions: np.ndarray,
    orientations: np.ndarray,
    bumpiness: np.ndarray,
    commands: np.ndarray,
    cost_names: Sequence[str],
    costs: np.ndarray,
    chosen: int,
    goal: Sequence[float],
    latency: float,
    samples_used: int | None = None,
) -> Any:
    """``samples_used``: the plan's K, when more were rolled out than the message carries (default: all).

    The message has the compact layout (Plan.msg): positions to within
    ``position_step / 2`` (1 cm unless a step is longer than 1.26 m),
    bumpiness on a square-root scale of 8 bits, sub-costs and first commands
    in float16, total costs in float32, and the chosen sample's commands and
    orientations whole; :func:`plan_view` gives them back in their shapes."""
    positions = np.asarray(positions, dtype=np.float64)
    k, h, _ = positions.shape
    costs = np.asarray(costs, dtype=np.float32).reshape(k, len(cost_names))
    if not 0 <= chosen < k:
        raise ValueError(f"chosen index {chosen} outside 0..{k - 1}")
    orientations = np.asarray(orientations, dtype=np.float32).reshape(k, h, 3)
    commands = np.asarray(commands, dtype=np.float32).reshape(k, h, 2)
    step, positions_q = _quantise_positions(positions)
    bump_step, bump_q = _quantise_bumpiness(np.asarray(bumpiness, dtype=np.float64).reshape(k, h))
    cost_scale = _f16_scale(costs)
    empty = np.zeros(0, np.float32)
    return _m("cropnav_msgs/msg/Plan")(
        header=header(t, BASE_FRAME),
        model=model,
        num_samples=k,
        horizon=h,
        dt=float(dt),
        positions=empty,
        orientations=empty,
        bumpiness=empty,
        commands=empty,
        cost_names=list(cost_names),
        costs=empty,
        total_cost=costs.sum(axis=1).astype(np.float32),
        chosen=int(chosen),
        goal=_point(goal),
        latency=float(latency),
        samples_used=int(k if samples_used is None else samples_used),
        position_step=step,
        positions_q=positions_q.reshape(-1),
        bumpiness_step=bump_step,
        bumpiness_q=bump_q.reshape(-1),
        cost_scale=cost_scale,
        costs_f16=(costs / cost_scale).astype(np.float16).view(np.uint16).reshape(-1),
        command0_f16=commands[:, 0, :].astype(np.float16).view(np.uint16).reshape(-1),
        chosen_commands=commands[chosen].reshape(-1),
        chosen_orientations=orientations[chosen].reshape(-1),
    )


_NOT_FINITE_Q = -128  # positions_q: this position is not finite


def _quantise_positions(positions: np.ndarray) -> tuple[float, np.ndarray]:
    """(position_step, (K, H, 3) int8 steps): the running sum of the steps,
    times position_step, is within position_step / 2 of every finite position
    (the rounding is of the positions, not of the steps, so it does not add up)."""
    finite = np.isfinite(positions).all(axis=-1)
    p = np.where(finite[..., None], positions, 0.0)
    # a non-finite position repeats the one before it (its step is marked, not summed)
    held = np.maximum.accumulate(np.where(finite, np.arange(p.shape[1]), -1), axis=1)
    p = np.where((held >= 0)[..., None], np.take_along_axis(p, np.maximum(held, 0)[..., None], axis=1), 0.0)
    prev = np.concatenate([np.zeros_like(p[:, :1]), p[:, :-1]], axis=1)
    biggest = float(np.abs(p - prev).max()) if p.size else 0.0
    # the message's float32 step; |round(a) - round(b)| <= |a - b| + 1 <= 127
    step = float(np.float32(max(0.01, biggest / 126.0)))
    counts = np.rint(p / step).astype(np.int64)
    q = np.diff(counts, axis=1, prepend=0)
    q = np.where(finite[..., None], q, _NOT_FINITE_Q)
    return step, q.astype(np.int8)


def _positions_from_q(step: float, q: np.ndarray) -> np.ndarray:
    bad = (q == _NOT_FINITE_Q).any(axis=-1)
    counts = np.cumsum(np.where(bad[..., None], 0, q.astype(np.int64)), axis=1)
    return np.where(bad[..., None], np.nan, counts * float(step))


def _quantise_bumpiness(b: np.ndarray) -> tuple[float, np.ndarray]:
    """(bumpiness_step, uint8 codes): bumpiness ~ (q * step)^2, to within a
    step of its square root; negative or non-finite predictions read 0."""
    r = np.sqrt(np.clip(np.nan_to_num(b, nan=0.0, posinf=0.0, neginf=0.0), 0.0, None))
    top = float(r.max()) if r.size else 0.0
    step = float(np.float32(top / 255.0)) if top > 0 else 1.0
    while r.size and np.rint(top / step) > 255:  # float32 rounding of the step
        step = float(np.nextafter(np.float32(step), np.float32(np.inf)))
    return step, np.rint(r / step).astype(np.uint8)


def _f16_scale(costs: np.ndarray) -> float:
    """A power of two that keeps the finite sub-costs inside float16's range."""
    finite = np.abs(costs[np.isfinite(costs)])
    top = float(finite.max()) if finite.size else 0.0
    return float(2.0 ** max(0, math.ceil(math.log2(top / 32768.0)))) if top > 32768.0 else 1.0


def _f16(bits: Any) -> np.ndarray:
    return np.asarray(bits, dtype=np.uint16).view(np.float16).astype(np.float32)


def plan_view(message: Any) -> PlanView:
    """Reshape a Plan's arrays (either layout); raises ValueError if their sizes disagree."""
    k, h, c = int(message.num_samples), int(message.horizon), len(message.cost_names)
    try:
        if k < 0 or h < 0:
            raise ValueError("negative sizes")
        chosen = int(message.chosen)
        if float(getattr(message, "position_step", 0.0)) > 0:  # the compact layout
            positions = _positions_from_q(message.position_step, np.asarray(message.positions_q).reshape(k, h, 3))
            bumpiness = (np.asarray(message.bumpiness_q).reshape(k, h) * np.float64(message.bumpiness_step)) ** 2
            costs = _f16(message.costs_f16).reshape(k, c) * np.float32(message.cost_scale)
            # what is not carried for every sample reads NaN
            commands = np.full((k, h, 2), np.nan, np.float32)
            orientations = np.full((k, h, 3), np.nan, np.float32)
            if h:
                commands[:, 0, :] = _f16(message.command0_f16).reshape(k, 2)
            if 0 <= chosen < k:
                commands[chosen] = np.asarray(message.chosen_commands).reshape(h, 2)
                orientations[chosen] = np.asarray(message.chosen_orientations).reshape(h, 3)
        else:  # logs from before it: float32 arrays
            positions = np.asarray(message.positions).reshape(k, h, 3)
            orientations = np.asarray(message.orientations).reshape(k, h, 3)
            bumpiness = np.asarray(message.bumpiness).reshape(k, h)
            commands = np.asarray(message.commands).reshape(k, h, 2)
            costs = np.asarray(message.costs).reshape(k, c)
        return PlanView(
            stamp=stamp_seconds(message.header.stamp),
            model=message.model,
            dt=float(message.dt),
            positions=positions,
            orientations=orientations,
            bumpiness=bumpiness,
            commands=commands,
            cost_names=tuple(message.cost_names),
            costs=costs,
            total_cost=np.asarray(message.total_cost).reshape(k),
            chosen=chosen,
            goal=np.array([message.goal.x, message.goal.y, message.goal.z]),
            latency=float(message.latency),
            samples_used=int(message.samples_used),
        )
    except ValueError as exc:
        raise ValueError(f"inconsistent Plan message (K={k}, H={h}, C={c}): {exc}") from None


# --- transforms -----------------------------------------------------------------


def odom_tf_message(odom: Any) -> Any:
    """/tf's odom -> base_link from an Odometry (the VIO), stamped as it is: what
    tf listeners, Foxglove and ``ros2 bag play`` need to place the robot."""
    p, q = odom.pose.pose.position, odom.pose.pose.orientation
    transform = _m("geometry_msgs/msg/Transform")(
        translation=_vec3((p.x, p.y, p.z)), rotation=_quat((q.x, q.y, q.z, q.w))
    )
    stamped = _m("geometry_msgs/msg/TransformStamped")(
        header=_m("std_msgs/msg/Header")(stamp=odom.header.stamp, frame_id=odom.header.frame_id or ODOM_FRAME),
        child_frame_id=odom.child_frame_id or BASE_FRAME,
        transform=transform,
    )
    return _m("tf2_msgs/msg/TFMessage")(transforms=[stamped])
