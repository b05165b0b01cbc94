"""The MuJoCo simulator: a generated straw-blanket course and the Raicart car.

Rendering is headless: MUJOCO_GL defaults to ``egl`` (Mesa's llvmpipe on a
CPU, the vendor driver on a GPU); set MUJOCO_GL=osmesa before importing if
EGL is unavailable (slower). See docs/SIM.md.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from .car import LIMITS, CarParams  # noqa: E402
from .course import (  # noqa: E402
    TERRAIN_TYPES,
    Appearance,
    AppearanceRanges,
    Course,
    CourseParams,
    Tree,
    generate_course,
)
from .driver import GroundTruth, SimDriver, SimState, TerminationParams  # noqa: E402
from .sensors import SensorParams  # noqa: E402

__all__ = [
    "LIMITS",
    "TERRAIN_TYPES",
    "Appearance",
    "AppearanceRanges",
    "CarParams",
    "Course",
    "CourseParams",
    "GroundTruth",
    "SensorParams",
    "SimDriver",
    "SimState",
    "TerminationParams",
    "Tree",
    "generate_course",
]
