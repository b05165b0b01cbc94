"""Write docs/gallery/*.png: what the robot's camera sees in the simulator.

Frames are the camera's own 336x188 images (noise-free renders of the
CameraFrame the driver returns): the straw path from the start, the road edge
and its ditch, a tree at the road edge, the depth image, the same view "two
months later", plus a chase view of the car and a map of the course.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import mujoco
import numpy as np

from robot_agent.sim.course import Appearance, ground_texture
from robot_agent.sim.driver import SimDriver
from robot_agent.sim.scenarios import place_on_course

DEFAULT_OUT = Path(__file__).resolve().parents[2] / "docs" / "gallery"


def _bgr(rgb: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(rgb[:, :, ::-1])


def depth_colormap(depth: np.ndarray, max_m: float = 15.0) -> np.ndarray:
    """Turbo colour map of a depth image (RGB), black where there is no return."""
    v = np.clip(depth / max_m * 255.0, 0, 255).astype(np.uint8)
    col = cv2.applyColorMap(v, cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    col[depth <= 0] = 0
    return col


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (8 + 7 * len(text), 16), (0, 0, 0), -1)
    cv2.putText(out, text, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def course_map(drv: SimDriver, scale: float = 0.1) -> np.ndarray:
    """The ground texture from above (north up), start and goals marked."""
    c = drv.course
    tex = ground_texture(c, drv.appearance)
    k = c.params.texel / scale
    img = cv2.resize(tex, None, fx=k, fy=k, interpolation=cv2.INTER_AREA)
    for t in c.trees:
        x, y = (t.x - c.x0) / scale, (t.y - c.y0) / scale
        cv2.circle(img, (int(x), int(y)), max(4, int(t.radius / scale)), (40, 25, 10), -1)
    for dist, col in ((0.0, (255, 255, 255)), (15.0, (255, 60, 60)), (25.0, (255, 160, 0)), (45.0, (255, 255, 0))):
        x, y = (c.point_along(dist) - (c.x0, c.y0)) / scale
        cv2.circle(img, (int(x), int(y)), 6, col, 2)
    return np.flipud(img).copy()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m robot_agent.sim.gallery", description=__doc__.split("\n")[0])
    ap.add_argument("--world-seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    drv = SimDriver(world_seed=args.world_seed)
    c = drv.course
    shots: dict[str, np.ndarray] = {}

    drv.reset()
    rgb, depth = drv.render_view()
    shots["straw_path"] = rgb
    depth[depth > drv.sensor_params.depth_max] = 0.0  # as the driver's frames: no return
    shots["depth"] = depth_colormap(depth)

    place_on_course(drv, 20.0, 0.55, heading_offset=math.radians(35))
    shots["road_edge_ditch"] = drv.render_view()[0]

    edge = [t for t in c.trees if 8.0 < float(c.frenet(t.x, t.y)[0]) < 55.0 and abs(float(c.frenet(t.x, t.y)[1])) < 2.6]
    if edge:
        t = edge[0]
        s, d = c.frenet(t.x, t.y)
        place_on_course(drv, float(s) - 4.0, 0.35 * math.copysign(1.0, float(d)))
        shots["tree_ahead"] = drv.render_view()[0]

    # chase view: behind and above the car, at the start of the path
    drv.reset()
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = (1.5, 0.0, 0.2)
    cam.distance, cam.azimuth, cam.elevation = 4.0, 15.0, -22.0
    shots["chase_view"] = drv.render_view(cam, size=(672, 376), lod=0)[0]
    drv.close()

    later = SimDriver(world_seed=args.world_seed, appearance=Appearance.two_months_later())
    shots["two_months_later"] = later.render_view()[0]
    later.close()

    for name, img in shots.items():
        cv2.imwrite(str(out / f"{name}.png"), _bgr(img))
    cv2.imwrite(str(out / "course_map.png"), _bgr(course_map(drv)))

    tiles = [_label(shots[k], k.replace("_", " ")) for k in
             ("straw_path", "depth", "road_edge_ditch", "tree_ahead", "two_months_later") if k in shots]
    tiles.append(_label(cv2.resize(shots["chase_view"], (336, 188), interpolation=cv2.INTER_AREA), "chase view"))
    while len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + 2]) for i in range(0, len(tiles), 2)]
    sheet = np.vstack(rows)
    cv2.imwrite(str(out / "gallery.png"), _bgr(sheet))
    for p in sorted(out.glob("*.png")):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
