"""The 3D scene, served by viser on 127.0.0.1 and embedded in the page.

It shows, in odom: the robot (a box the car's size, its axes and the camera
frustum), the path it drove, the depth image as a point cloud coloured from
the camera, every sampled trajectory of the last plan coloured by total cost
like the overlay (the chosen one magenta and thicker), and the goal.
Shift-click on the ground proposes a goal (the ray meets the plane of the
robot's wheels): the pages fill it in, and only the browser holding control
can send it, through the guarded API.

The scene is reached only through the dashboard's own entrance: viser binds
127.0.0.1 and takes a connection only from :func:`mount_scene_proxy`'s bridge
(``/scene/`` on the dashboard's port, behind its token and Origin checks),
which presents a secret header that no browser page can send; any other
WebSocket to viser's port is closed at once and its clicks are ignored.

viser serves its own client bundle from its package: nothing is downloaded.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from fastapi import WebSocket  # at module level: FastAPI resolves the bridge's annotations here

from cropnav.planner.geometry import matrix_to_quat

from .live import LiveState
from .overlay import CHOSEN_RGB, GOAL_RGB, cost_colors

__all__ = ["Scene", "depth_points", "mount_scene_proxy", "SCENE_HEADER"]

SCENE_HEADER = "X-Cropnav-Scene"  # the bridge's secret, on its connection to viser

log = logging.getLogger(__name__)

ROBOT_SIZE = (0.77, 0.50, 0.30)  # m; the 1/5-scale car's body
CLOUD_STRIDE = 4  # every 4th pixel in u and v
UPDATE_HZ = 4.0
FOLLOW_OFFSET = np.array([-3.5, 0.0, 2.3])  # m, in base_link: behind and above
SCENE_FOLDER = "Scene: help, follow robot"  # the folder holding the scene's own controls


def _wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    x, y, z, w = matrix_to_quat(R)
    return (float(w), float(x), float(y), float(z))


def depth_points(
    camera, depth: np.ndarray, rgb: np.ndarray | None, *, stride: int = CLOUD_STRIDE, max_range: float = 15.0
):
    """(N, 3) base_link points and (N, 3) uint8 colours from a depth image
    (every ``stride``-th pixel; zero depth and beyond ``max_range`` dropped)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    d = depth[v, u]
    keep = (d > 0) & (d < max_range) & np.isfinite(d)
    u, v, d = u[keep].astype(np.float64), v[keep].astype(np.float64), d[keep].astype(np.float64)
    # depth pixel -> colour-camera pixel when their sizes differ
    su, sv = camera.width / w, camera.height / h
    uc, vc = (u + 0.5) * su - 0.5, (v + 0.5) * sv - 0.5
    p_cam = np.stack([(uc - camera.cx) / camera.fx * d, (vc - camera.cy) / camera.fy * d, d], axis=1)
    T = camera.T_base_camera
    p_base = p_cam @ T[:3, :3].T + T[:3, 3]
    if rgb is not None and rgb.shape[:2] == (camera.height, camera.width):
        ci = np.clip(np.round(vc).astype(int), 0, camera.height - 1)
        cj = np.clip(np.round(uc).astype(int), 0, camera.width - 1)
        colors = rgb[ci, cj]
    else:
        t = np.clip(d / max_range, 0, 1)
        colors = (np.stack([1 - t, 0.6 * np.ones_like(t), t], axis=1) * 255).astype(np.uint8)
    return p_base, colors


class Scene:
    """A viser server drawing :class:`LiveState` in 3D; updates at 4 Hz."""

    def __init__(
        self,
        live: LiveState,
        *,
        port: int = 8081,
        host: str = "127.0.0.1",
        on_goal: Callable[[np.ndarray], None] | None = None,
    ):
        import viser

        if host not in ("127.0.0.1", "localhost", "::1"):
            log.warning("the 3D scene binds %s: it is reachable beyond this machine", host)
        if port == 0:
            import socket

            with socket.socket() as s:
                s.bind((host, 0))
                port = s.getsockname()[1]
        self.live = live
        self.on_goal = on_goal
        self.secret = secrets.token_urlsafe(24)
        self._trusted: set[int] = set()
        self.refused = 0  # connections to viser's port without the bridge's secret
        self.server = viser.ViserServer(host=host, port=port, verbose=False, label="cropnav")
        self.port = int(self.server.get_port())
        self.server._websock_server.on_client_connect(self._gate)  # viser 1.x: before any message of the client
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seen: dict[str, Any] = {}
        self._offsets: dict[int, np.ndarray] = {}
        self.updates = 0
        self.goals_clicked = 0
        self._setup()

    def _setup(self) -> None:
        s = self.server
        s.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False, control_width="small")
        s.scene.set_up_direction("+z")
        s.scene.add_grid("/grid", width=60.0, height=60.0, plane="xy", cell_size=1.0, section_size=5.0)
        s.scene.add_frame("/odom", axes_length=0.6, axes_radius=0.015)
        self.robot = s.scene.add_frame("/robot", axes_length=0.5, axes_radius=0.02)
        s.scene.add_box(
            "/robot/body",
            color=(60, 120, 200),
            dimensions=ROBOT_SIZE,
            position=(0.0, 0.0, ROBOT_SIZE[2] / 2 + 0.08),
            opacity=0.85,
        )
        # The page has the controls; keep the view clear. Where the scene is
        # wider than 576 px viser floats its control panel and minimize()
        # collapses it (also for viewers that connect later: it is replayed).
        # Narrower (a phone) viser shows a bottom sheet instead, which ignores
        # minimize() and always opens expanded: there only the folder, shut,
        # keeps it to its title bar and one row. One tap opens either.
        with s.gui.add_folder(SCENE_FOLDER, expand_by_default=False):
            s.gui.add_markdown(
                "Robot, path, depth cloud, sampled trajectories coloured by total cost "
                "(magenta: chosen), goal (red).\n\n**Shift-click** the ground to set a goal."
            )
            self.follow = s.gui.add_checkbox("Follow robot", initial_value=True)
        s.gui.main_panel.minimize()

        @s.on_client_connect
        def _(client: Any) -> None:
            if not self._admit(client):
                return
            pose = self.live.pose()
            t = pose[1] if pose is not None else np.zeros(3)
            R = pose[0] if pose is not None else np.eye(3)
            offset = R @ FOLLOW_OFFSET
            self._offsets[client.client_id] = offset
            # position first: viser moves look_at along with the position
            client.camera.position = tuple((t + offset).tolist())
            client.camera.look_at = tuple(t.tolist())

        @self.follow.on_update
        def _(event: Any) -> None:
            # when following again, start from where each viewer looks from now
            if self.follow.value:
                for client_id, client in list(self.server.get_clients().items()):
                    try:
                        self._offsets[client_id] = np.asarray(client.camera.position) - np.asarray(
                            client.camera.look_at
                        )
                    except Exception:  # noqa: BLE001
                        pass

        @s.on_client_disconnect
        def _(client: Any) -> None:
            self._trusted.discard(client.client_id)

        @s.scene.on_click(modifier="shift")
        def _(event: Any) -> None:
            if getattr(event.client, "client_id", None) not in self._trusted:
                return  # not through the guarded bridge: ignored
            self._clicked(np.asarray(event.ray_origin, float), np.asarray(event.ray_direction, float))

    async def _gate(self, connection: Any) -> None:
        """viser's own connect hook, at the handshake: a connection without the
        bridge's secret header is closed at once (and its clicks never count)."""
        client_id = getattr(connection, "client_id", None)
        live = None
        with contextlib.suppress(Exception):
            live = self.server._websock_server._live_connections.get(client_id)  # viser 1.x internals
        given = None
        with contextlib.suppress(Exception):
            given = live.request.headers.get(SCENE_HEADER)
        if given is not None and secrets.compare_digest(str(given), self.secret):
            self._trusted.add(client_id)
            return
        self.refused += 1
        log.warning("closed a 3D-scene connection that did not come through the dashboard's entrance")
        if live is not None:
            with contextlib.suppress(Exception):
                await live.close(1008, "use the dashboard's entrance")

    def _admit(self, client: Any) -> bool:
        return client.client_id in self._trusted

    def _clicked(self, origin: np.ndarray, direction: np.ndarray) -> None:
        pose = self.live.pose()
        z = float(pose[1][2]) if pose is not None else 0.0
        if abs(direction[2]) < 1e-6:
            return
        s = (z - origin[2]) / direction[2]
        if s <= 0:
            return
        p = origin + s * direction
        self.goals_clicked += 1
        if self.on_goal is not None:
            threading.Thread(target=self.on_goal, args=(p,), daemon=True).start()

    def start(self) -> Scene:
        self._thread = threading.Thread(target=self._run, name="viser-scene", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3)
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001
            pass

    def _run(self) -> None:
        while not self._stop.wait(1.0 / UPDATE_HZ):
            try:
                self.update()
            except Exception:  # noqa: BLE001 - the scene must not take the dashboard down
                log.exception("3D scene update failed")

    def _changed(self, key: str, value: Any) -> bool:
        if value is None or self._seen.get(key) is value:
            return False
        self._seen[key] = value
        return True

    def update(self) -> None:
        live = self.live
        scene = self.server.scene
        pose = live.pose()
        if pose is None:
            return
        R, t = pose
        last = self._seen.get("robot_t")
        if self.follow.value and (last is None or np.linalg.norm(t - last) > 0.01):
            # look at the robot from the viewer's offset (the reported camera lags
            # behind what was set, so the offset is kept here, not read back)
            for client_id, client in list(self.server.get_clients().items()):
                offset = self._offsets.setdefault(client_id, R @ FOLLOW_OFFSET)
                try:
                    with client.atomic():
                        client.camera.position = tuple((t + offset).tolist())
                        client.camera.look_at = tuple(t.tolist())
                except Exception:  # noqa: BLE001 - a client that left meanwhile
                    pass
            self._seen["robot_t"] = t.copy()
        self.robot.position = tuple(t.tolist())
        self.robot.wxyz = _wxyz(R)
        cam = live.camera
        if self._changed("camera", cam):
            Tc = cam.T_base_camera
            fov = 2 * np.arctan2(cam.height / 2, cam.fy)
            scene.add_camera_frustum(
                "/robot/camera",
                fov=float(fov),
                aspect=cam.width / cam.height,
                scale=0.25,
                wxyz=_wxyz(Tc[:3, :3]),
                position=tuple(Tc[:3, 3].tolist()),
                color=(230, 230, 230),
            )
        with live.lock:
            path = np.asarray(live.path, dtype=np.float64) if len(live.path) >= 2 else None
            path_len = len(live.path)
            plan = live.plan
            plan_pose = getattr(live, "plan_pose", None)
            status = live.status
            depth_msg = live.depth_msg
        if path is not None and self._seen.get("path_len") != path_len:
            self._seen["path_len"] = path_len
            if len(path) > 4000:
                path = path[:: int(np.ceil(len(path) / 4000))]
            segs = np.stack([path[:-1], path[1:]], axis=1).astype(np.float32)
            scene.add_line_segments("/path", segs, colors=(255, 210, 80), thickness=3.0, thickness_units="screen")
        if cam is not None and self._changed("depth", depth_msg):
            depth = live.depth_array()
            rgb = None
            with live.lock:
                jpeg = live.frame_jpeg
            if jpeg is not None:
                try:
                    import cv2

                    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                    rgb = bgr[:, :, ::-1] if bgr is not None else None
                except Exception:  # noqa: BLE001
                    rgb = None
            if depth is not None:
                p_base, colors = depth_points(cam, depth, rgb)
                p_odom = p_base @ R.T + t
                scene.add_point_cloud(
                    "/cloud", p_odom.astype(np.float32), colors=colors, point_size=0.05, point_shape="square"
                )
        if self._changed("plan", plan):
            # the plan's positions are in base_link when it was made: place them with the
            # pose at that time (odometry), so they stay on the ground as the car drives on
            Rp, tp = plan_pose if plan_pose is not None else (R, t)
            pos = np.asarray(plan.positions, dtype=np.float64)
            K, H, _ = pos.shape
            start = np.zeros((K, 1, 3))
            full = np.concatenate([start, pos], axis=1) @ Rp.T + tp  # (K, H+1, 3)
            colors = cost_colors(plan.total_cost)
            others = [k for k in range(K) if k != plan.chosen]
            if others:
                segs = np.stack([full[others, :-1], full[others, 1:]], axis=2).reshape(-1, 2, 3)
                seg_colors = np.repeat(colors[others], H, axis=0)
                seg_colors = np.repeat(seg_colors[:, None, :], 2, axis=1)
                scene.add_line_segments(
                    "/plan/samples", segs.astype(np.float32), colors=seg_colors, thickness=1.5, thickness_units="screen"
                )
            if 0 <= plan.chosen < K:
                c = full[plan.chosen]
                segs = np.stack([c[:-1], c[1:]], axis=1).astype(np.float32)
                scene.add_line_segments(
                    "/plan/chosen", segs, colors=CHOSEN_RGB, thickness=5.0, thickness_units="screen"
                )
        if status is not None and self._changed("status", status):
            if status.has_goal:
                g = (status.goal.x, status.goal.y, status.goal.z)
                scene.add_icosphere("/goal", radius=0.25, color=GOAL_RGB, position=g)
                scene.add_label("/goal/label", "goal", position=(0.0, 0.0, 0.5))
            elif self._seen.get("goal_shown"):
                scene.remove_by_name("/goal")
            self._seen["goal_shown"] = bool(status.has_goal)
        self.updates += 1
        self._seen["time"] = time.monotonic()


# --- the scene behind the dashboard's entrance -----------------------------------------------


def _viser_build():
    from pathlib import Path

    import viser

    return Path(viser.__file__).resolve().parent / "client" / "build"


def mount_scene_proxy(app: Any, get_scene: Callable[[], Scene | None], *, limits: Any = None) -> None:
    """Serve the 3D scene at ``/scene/`` on ``app``: viser's client bundle from
    its package, and its WebSocket bridged to viser on 127.0.0.1 with the
    secret header. The app's guard (token, Host, body limit) and the Origin
    check below apply, as to every other route."""
    from fastapi import HTTPException
    from fastapi.responses import FileResponse, RedirectResponse

    build = _viser_build()

    @app.get("/scene", include_in_schema=False)
    async def scene_root() -> RedirectResponse:
        return RedirectResponse("/scene/", status_code=307)

    @app.get("/scene/", include_in_schema=False)
    async def scene_page() -> FileResponse:
        if get_scene() is None:
            raise HTTPException(404, "no 3D scene (started with --no-scene)")
        return FileResponse(build / "index.html", headers={"Cache-Control": "no-store"})

    async def bridge(websocket: WebSocket) -> None:
        from websockets.asyncio.client import connect

        scene = get_scene()
        origin = websocket.headers.get("origin")
        if origin and origin.split("://", 1)[-1] != websocket.headers.get("host", ""):
            await websocket.close(code=1008, reason="cross-origin")
            return
        if scene is None:
            await websocket.close(code=1008, reason="no 3D scene")
            return
        release = limits.admit(websocket) if limits is not None else None
        if limits is not None and release is None:
            await websocket.close(code=1013, reason="too many connections")
            return
        try:
            offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
            proto = next((p for p in offered if p.startswith("viser-v")), None)
            try:
                upstream = await connect(
                    f"ws://127.0.0.1:{scene.port}/",
                    subprotocols=[proto] if proto else None,
                    additional_headers={SCENE_HEADER: scene.secret},
                    max_size=50 * 1024 * 1024,
                    compression=None,
                    open_timeout=5,
                )
            except Exception as exc:  # noqa: BLE001
                log.warning("the 3D scene did not answer: %s", exc)
                await websocket.close(code=1011, reason="the 3D scene did not answer")
                return
            await websocket.accept(subprotocol=proto)

            async def down() -> None:
                async for message in upstream:
                    if isinstance(message, bytes):
                        await websocket.send_bytes(message)
                    else:
                        await websocket.send_text(message)

            async def up() -> None:
                while True:
                    message = await websocket.receive()
                    if message["type"] == "websocket.disconnect":
                        return
                    if message.get("bytes") is not None:
                        await upstream.send(message["bytes"])
                    elif message.get("text") is not None:
                        await upstream.send(message["text"])

            tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
            try:
                await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for task in tasks:
                    task.cancel()
                for task in tasks:
                    with contextlib.suppress(BaseException):
                        await task
                with contextlib.suppress(Exception):
                    await upstream.close()
                with contextlib.suppress(Exception):
                    await websocket.close()
        finally:
            if release is not None:
                release()

    app.add_api_websocket_route("/scene", bridge)
    app.add_api_websocket_route("/scene/", bridge)
