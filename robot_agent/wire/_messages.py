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
    """``samples_used``: the plan's K, when more were rolled out than the message carries (default: all)."""
    positions = np.asarray(positions, dtype=np.float32)
    k, h, _ = positions.shape
    costs = np.asarray(costs, dtype=np.float32).reshape(k, len(cost_names))
    if not 0 <= chosen < k:
        raise ValueError(f"chosen index {chosen} outside 0..{k - 1}")
    return _m("cropnav_msgs/msg/Plan")(
        header=header(t, BASE_FRAME),
        model=model,
        num_samples=k,
        horizon=h,
        dt=float(dt),
        positions=positions.reshape(-1),
        orientations=np.asarray(orientations, dtype=np.float32).reshape(-1),
        bumpiness=np.asarray(bumpiness, dtype=np.float32).reshape(-1),
        commands=np.asarray(commands, dtype=np.float32).reshape(-1),
        cost_names=list(cost_names),
        costs=costs.reshape(-1),
        total_cost=costs.sum(axis=1).astype(np.float32),
        chosen=int(chosen),
        goal=_point(goal),
        latency=float(latency),
        samples_used=int(k if samples_used is None else samples_used),
    )


def plan_view(message: Any) -> PlanView:
    """Reshape a Plan's flat arrays; raises ValueError if their sizes disagree."""
    k, h, c = int(message.num_samples), int(message.horizon), len(message.cost_names)
    try:
        return PlanView(
            stamp=stamp_seconds(message.header.stamp),
            model=message.model,
            dt=float(message.dt),
            positions=np.asarray(message.positions).reshape(k, h, 3),
            orientations=np.asarray(message.orientations).reshape(k, h, 3),
            bumpiness=np.asarray(message.bumpiness).reshape(k, h),
            commands=np.asarray(message.commands).reshape(k, h, 2),
            cost_names=tuple(message.cost_names),
            costs=np.asarray(message.costs).reshape(k, c),
            total_cost=np.asarray(message.total_cost).reshape(k),
            chosen=int(message.chosen),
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
