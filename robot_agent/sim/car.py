"""The car: a 1/5-scale Ackermann RC chassis like the paper's Raicart.

0.77 x 0.50 x 0.48 m, 14 kg, four wheels on sprung slide joints, front
steering knuckles with Ackermann geometry, four velocity-servoed wheels with
a torque limit (the BLDC motor and its speed controller), a Zed2-like camera
on a mast and an IMU near the centre of mass.

``base_link`` is the chassis body frame: origin on the ground under the
centre of the rear axle (at nominal ride height), x forward, y left, z up.
The same kinematic tree (joint for joint) is written into the physics model
and into the render-only model, so ``qpos`` can be copied between them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cropnav.planner.geometry import CameraModel, matrix_to_quat

from ..driver import CommandLimits

__all__ = ["CarParams", "LIMITS", "WHEELS", "ackermann", "camera_model", "car_xml"]

WHEELS = ("fl", "fr", "rl", "rr")

# What the actuators can do (documented in docs/SIM.md).
LIMITS = CommandLimits(
    max_speed=3.0,
    min_speed=-1.0,
    max_steering=0.40,
    max_accel=2.0,
    max_steering_rate=2.0,
)


@dataclasses.dataclass(frozen=True)
class CarParams:
    wheelbase: float = 0.50
    track: float = 0.42  # wheel centre to wheel centre
    wheel_radius: float = 0.10
    wheel_width: float = 0.08
    chassis_mass: float = 11.6
    knuckle_mass: float = 0.1
    wheel_mass: float = 0.5  # 11.6 + 4 * (0.1 + 0.5) = 14.0 kg
    com: tuple[float, float, float] = (0.25, 0.0, 0.17)
    suspension_stiffness: float = 1200.0  # N/m per wheel
    suspension_damping: float = 50.0  # N s/m per wheel
    suspension_travel: float = 0.05  # +- m
    steer_kp: float = 40.0  # N m / rad
    steer_damping: float = 0.8
    drive_kv: float = 3.0  # N m per rad/s of wheel speed error
    drive_torque: float = 1.5  # N m per wheel (4 x 15 N at the ground)
    wheel_friction: float = 0.9
    tyre_solref: tuple[float, float] = (0.03, 1.0)  # tyre compliance (time constant s, damping ratio)
    # camera optical centre in base_link and its downward pitch
    camera_pos: tuple[float, float, float] = (0.58, 0.0, 0.44)
    camera_pitch: float = math.radians(12.0)
    width: int = 336
    height: int = 188
    fx: float = 132.0  # Zed2 at 336x188: ~104 deg horizontal field of view
    imu_pos: tuple[float, float, float] = (0.25, 0.0, 0.15)
    limits: CommandLimits = LIMITS

    @property
    def mass(self) -> float:
        return self.chassis_mass + 4 * (self.knuckle_mass + self.wheel_mass)

    @property
    def fovy_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.height / self.fx))

    def wheel_xy(self) -> dict[str, tuple[float, float]]:
        L, t = self.wheelbase, 0.5 * self.track
        return {"fl": (L, t), "fr": (L, -t), "rl": (0.0, t), "rr": (0.0, -t)}


def camera_rotation(p: CarParams) -> np.ndarray:
    """Columns: the optical frame's x (right), y (down), z (forward) in base_link."""
    c, s = math.cos(p.camera_pitch), math.sin(p.camera_pitch)
    z = np.array([c, 0.0, -s])
    x = np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def camera_model(p: CarParams) -> CameraModel:
    """Intrinsics (pixel-index convention: pixel (0, 0)'s centre is u = v = 0)."""
    T = np.eye(4)
    T[:3, :3] = camera_rotation(p)
    T[:3, 3] = p.camera_pos
    return CameraModel(
        width=p.width,
        height=p.height,
        fx=p.fx,
        fy=p.fx,
        cx=(p.width - 1) / 2.0,
        cy=(p.height - 1) / 2.0,
        T_base_camera=T,
    )


def ackermann(p: CarParams, steering: float, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Wheel steering angles (fl, fr) and wheel surface speeds (fl, fr, rl, rr)
    for a bicycle steering angle and the speed of the rear axle centre."""
    L, t = p.wheelbase, 0.5 * p.track
    if abs(steering) < 1e-6:
        return np.zeros(2), np.full(4, speed)
    R = L / math.tan(steering)  # signed turn radius of the rear axle centre (+ left)
    dl = math.atan(L / (R - t))
    dr = math.atan(L / (R + t))
    vfl = speed * math.hypot(L, R - t) / abs(R)
    vfr = speed * math.hypot(L, R + t) / abs(R)
    vrl = speed * (R - t) / R
    vrr = speed * (R + t) / R
    return np.array([dl, dr]), np.array([vfl, vfr, vrl, vrr])


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def car_xml(p: CarParams, *, physics: bool) -> str:
    """The car body (a ``<body>`` element for the worldbody).

    physics=True: collision geoms (contype 0, conaffinity 1: they touch the
    world's geoms, never each other), inertia, the IMU site. physics=False:
    visual geoms and the camera; same joints.
    """
    r, w = p.wheel_radius, p.wheel_width
    R = camera_rotation(p)
    # MuJoCo cameras look along -z with +y up: x_cam = x_opt, y_cam = -y_opt.
    cam_x, cam_y = R[:, 0], -R[:, 1]
    col = 'contype="0" conaffinity="1"'
    vis = 'contype="0" conaffinity="0" group="1"'
    parts = ['<body name="chassis" pos="0 0 0">', '<freejoint name="root"/>']
    # chassis body origin is at the ground under the rear axle: the wheel
    # bodies sit r above it. Geoms below are in the chassis frame.
    if physics:
        cx, cy, cz = p.com
        m = p.chassis_mass
        ixx = m / 12 * (0.40**2 + 0.20**2)
        iyy = m / 12 * (0.70**2 + 0.20**2)
        izz = m / 12 * (0.70**2 + 0.40**2)
        parts.append(f'<inertial pos="{cx} {cy} {cz}" mass="{m}" diaginertia="{ixx:.4f} {iyy:.4f} {izz:.4f}"/>')
        parts += [
            f'<geom name="chassis_tub" type="box" size="0.36 0.15 0.05" pos="0.25 0 0.14" {col} friction="0.6"/>',
            f'<geom name="chassis_body" type="box" size="0.30 0.20 0.06" pos="0.25 0 0.24" {col} friction="0.6"/>',
            f'<geom name="bumper_front" type="box" size="0.025 0.22 0.045" pos="0.61 0 0.13" {col} friction="0.6"/>',
            f'<geom name="bumper_rear" type="box" size="0.02 0.20 0.04" pos="-0.115 0 0.13" {col} friction="0.6"/>',
            f'<geom name="mast" type="box" size="0.04 0.09 0.03" pos="{p.camera_pos[0] - 0.02} 0 {p.camera_pos[2] + 0.01}" {col}/>',
            f'<site name="imu" pos="{_fmt(p.imu_pos)}" size="0.01"/>',
        ]
    else:
        parts += [
            f'<geom type="box" size="0.36 0.15 0.05" pos="0.25 0 0.14" rgba="0.12 0.12 0.13 1" {vis}/>',
            f'<geom type="box" size="0.30 0.20 0.06" pos="0.25 0 0.24" rgba="0.75 0.1 0.08 1" {vis}/>',
            f'<geom type="box" size="0.025 0.22 0.045" pos="0.61 0 0.13" rgba="0.1 0.1 0.1 1" {vis}/>',
            f'<geom type="box" size="0.02 0.2 0.04" pos="-0.115 0 0.13" rgba="0.1 0.1 0.1 1" {vis}/>',
            f'<geom type="box" size="0.09 0.12 0.02" pos="0.25 0 0.32" rgba="0.2 0.2 0.22 1" {vis}/>',
            f'<geom type="cylinder" size="0.012 0.06" pos="{p.camera_pos[0] - 0.03} 0 {p.camera_pos[2] - 0.07}" rgba="0.3 0.3 0.3 1" {vis}/>',
            f'<geom type="box" size="0.015 0.088 0.016" pos="{p.camera_pos[0] - 0.012} 0 {p.camera_pos[2]}" rgba="0.15 0.15 0.16 1" {vis}/>',
        ]
    parts.append(
        f'<camera name="zed" pos="{_fmt(p.camera_pos)}" xyaxes="{_fmt(cam_x)} {_fmt(cam_y)}" fovy="{p.fovy_deg:.6f}"/>'
    )
    k, c = p.suspension_stiffness, p.suspension_damping
    sag = (p.chassis_mass * 9.81 / 4) / k
    for name, (x, y) in p.wheel_xy().items():
        front = name[0] == "f"
        parts.append(f'<body name="{name}_knuckle" pos="{x} {y} {r}">')
        parts.append(f'<inertial pos="0 0 0" mass="{p.knuckle_mass}" diaginertia="2e-4 2e-4 2e-4"/>')
        parts.append(
            f'<joint name="{name}_susp" type="slide" axis="0 0 1" range="{-p.suspension_travel} {p.suspension_travel}"'
            f' stiffness="{k}" springref="{-sag:.5f}" damping="{c}" armature="0.01"/>'
        )
        if front:
            parts.append(
                f'<joint name="{name}_steer" type="hinge" axis="0 0 1" range="-0.6 0.6" damping="{p.steer_damping}" armature="0.005"/>'
            )
        parts.append(f'<body name="{name}_wheel">')
        parts.append(f'<joint name="{name}_spin" type="hinge" axis="0 1 0" damping="0.02" armature="0.02"/>')
        if physics:
            iw = p.wheel_mass * r * r / 2
            ia = p.wheel_mass * (3 * r * r + w * w) / 12
            parts.append(f'<inertial pos="0 0 0" mass="{p.wheel_mass}" diaginertia="{ia:.5f} {iw:.5f} {ia:.5f}"/>')
            parts.append(
                f'<geom name="{name}_tyre" type="cylinder" size="{r} {w / 2}" euler="1.5707963 0 0" {col}'
                f' friction="{p.wheel_friction} 0.02 0.002" solref="{p.tyre_solref[0]} {p.tyre_solref[1]}"/>'
            )
        else:
            parts.append(
                f'<geom type="cylinder" size="{r} {w / 2}" euler="1.5707963 0 0" rgba="0.08 0.08 0.08 1" {vis}/>'
            )
            parts.append(
                f'<geom type="cylinder" size="{r * 0.55} {w / 2 + 0.002}" euler="1.5707963 0 0" rgba="0.7 0.7 0.7 1" {vis}/>'
            )
            parts.append(f'<geom type="box" size="{r * 0.5} {w / 2 + 0.004} 0.01" rgba="0.3 0.3 0.3 1" {vis}/>')
        parts.append("</body></body>")
    parts.append("</body>")
    return "\n".join(parts)


def actuators_xml(p: CarParams) -> str:
    out = ["<actuator>"]
    for name in WHEELS:
        out.append(
            f'<velocity name="{name}_drive" joint="{name}_spin" kv="{p.drive_kv}"'
            f' forcerange="{-p.drive_torque} {p.drive_torque}" forcelimited="true"/>'
        )
    for name in ("fl", "fr"):
        out.append(f'<position name="{name}_steer" joint="{name}_steer" kp="{p.steer_kp}" ctrlrange="-0.6 0.6"/>')
    out.append("</actuator>")
    return "\n".join(out)


def sensors_xml() -> str:
    return '<sensor><accelerometer name="accel" site="imu"/><gyro name="gyro" site="imu"/></sensor>'


def quat_wxyz_of_yaw(yaw: float, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternion of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    x, y, z, w = matrix_to_quat(Rz @ Ry @ Rx)
    return np.array([w, x, y, z])
