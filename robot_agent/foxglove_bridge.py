"""The agent, live in Foxglove: the Foxglove WebSocket protocol served with foxglove-sdk.

The bridge subscribes to the agent's own topics on the bus (no hook in the
loop) and offers them to Foxglove: every topic as it is on the wire (CDR,
with its ros2msg schema, which Foxglove decodes itself), ``/raicart/tf``
(odom -> base_link, made from each odometry message), and the plan drawn two
ways: ``/raicart/plan/annotations`` (foxglove ImageAnnotations: every
trajectory on the camera image, coloured by cost, the chosen one magenta) and
``/raicart/plan/scene`` (a SceneUpdate: the trajectories in 3D, in base_link
at the plan's time). Trajectories become pixels through
``CameraModel.project_base``, the projection the dashboard's overlay uses.

The server binds 127.0.0.1 by default. The protocol has no authentication,
so beyond loopback (``host`` not a loopback address) a token is required: the
SDK's server then stays on loopback and a relay on ``host`` admits only
WebSocket upgrades that carry the token (``?token=`` in the URL, or an
``Authorization: Bearer`` header), the dashboard's rule for its own servers.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import logging
import threading
import urllib.parse
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import ImageAnnotationsChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    ImageAnnotations,
    LinePrimitive,
    LinePrimitiveLineType,
    Point2,
    Point3,
    PointsAnnotation,
    PointsAnnotationType,
    SceneEntity,
    SceneUpdate,
    Timestamp,
)

from .wire import (
    TF,
    TOPICS,
    Bus,
    Topic,
    camera_model_from_info,
    msgdef,
    odom_tf_message,
    plan_view,
    serialize,
)

__all__ = ["FoxgloveBridge", "is_loopback", "plan_annotations", "plan_scene", "SUBPROTOCOLS"]

log = logging.getLogger(__name__)

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # what the SDK's server and Foxglove speak
CHOSEN = (1.0, 0.0, 170 / 255)  # the executed sequence: magenta, as on the dashboard


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _cost_colours(total: np.ndarray) -> np.ndarray:
    """(K, 4) RGBA on matplotlib's viridis (low cost dark, high yellow), the dashboard's map."""
    from matplotlib import colormaps

    total = np.asarray(total, dtype=np.float64)
    finite = total[np.isfinite(total)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    t = np.clip((np.nan_to_num(total, nan=hi, posinf=hi, neginf=lo) - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    return colormaps["viridis"](t)


def _order(view: Any) -> list[int]:
    """Trajectories drawn costliest first, so the cheap ones and the chosen one lie on top."""
    order = [int(k) for k in np.argsort(-np.nan_to_num(view.total_cost, nan=np.inf)) if k != view.chosen]
    return [*order, int(view.chosen)]


def _stamp(t: float) -> Timestamp:
    sec = int(t)
    return Timestamp(sec, min(999_999_999, int(round((t - sec) * 1e9))))


def plan_annotations(view: Any, camera: Any, *, thickness: float = 1.5) -> ImageAnnotations:
    """Every trajectory of a plan (``wire.plan_view``) on the camera image: a line
    strip per stretch in front of the camera, coloured by total cost."""
    K, H, _ = view.positions.shape
    uv, in_front = camera.project_base(view.positions.reshape(-1, 3))
    uv, ok = uv.reshape(K, H, 2), (in_front & np.all(np.isfinite(uv), axis=1)).reshape(K, H)
    colours = _cost_colours(view.total_cost)
    ts = _stamp(view.stamp)
    points = []
    for k in _order(view):
        rgba = (*CHOSEN, 1.0) if k == view.chosen else tuple(colours[k])
        colour = Color(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=0.9)
        width = thickness * (2 if k == view.chosen else 1)
        runs: list[list[Point2]] = [[]]
        for (u, v), good in zip(uv[k].tolist(), ok[k].tolist(), strict=True):
            if good:
                runs[-1].append(Point2(x=u, y=v))
            elif runs[-1]:
                runs.append([])  # behind the camera: the line breaks here
        for run in runs:
            if len(run) >= 2:
                points.append(
                    PointsAnnotation(
                        timestamp=ts,
                        type=PointsAnnotationType.LineStrip,
                        points=run,
                        outline_color=colour,
                        thickness=width,
                    )
                )
    return ImageAnnotations(points=points)


def plan_scene(view: Any) -> SceneUpdate:
    """The plan's trajectories in 3D: one entity in base_link at the plan's time
    (not frame-locked, so Foxglove keeps it on the ground it was planned over)."""
    colours = _cost_colours(view.total_cost)
    lines = []
    for k in _order(view):
        rgba = (*CHOSEN, 1.0) if k == view.chosen else tuple(colours[k])
        lines.append(
            LinePrimitive(
                type=LinePrimitiveLineType.LineStrip,
                thickness=4.0 if k == view.chosen else 1.5,
                scale_invariant=True,
                points=[Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in view.positions[k].tolist()],
                color=Color(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=0.8),
            )
        )
    entity = SceneEntity(timestamp=_stamp(view.stamp), frame_id="base_link", id="plan", lines=lines)
    return SceneUpdate(entities=[entity])


class FoxgloveBridge:
    """Serves one robot's topics from ``bus`` to Foxglove; :meth:`close` stops it."""

    def __init__(
        self, bus: Bus, *, host: str = "127.0.0.1", port: int = 8765, token: str | None = None, name: str = "cropnav"
    ):
        if not is_loopback(host) and not token:
            raise ValueError(f"serving Foxglove on {host} (beyond loopback) needs a token (--foxglove-token)")
        self.token = token
        self._relay: _TokenRelay | None = None
        relayed = not is_loopback(host)
        self._server = foxglove.start_server(name=name, host="127.0.0.1", port=0 if relayed else port)
        if relayed:
            self._relay = _TokenRelay(host=host, port=port, inner_port=self._server.port, token=str(token))
        self.port = self._relay.port if self._relay else self._server.port
        self._channels: dict[str, foxglove.Channel] = {}
        self.robot = bus.robot
        for topic in (*TOPICS.all(), TF):  # advertised at once, before their first message
            if topic is not TOPICS.CMD_TELEOP:
                self._channel(topic)
        self._camera_info: Any = None
        self._tf_static: Any = None
        self._subs: list[Any] = []
        for topic in TOPICS.all():
            if topic is not TOPICS.CMD_TELEOP:
                self._subs.append(bus.subscribe_raw(topic, lambda data, _t, topic=topic: self._forward(topic, data)))
        self._subs.append(bus.subscribe(TOPICS.ODOM, self._on_odom))
        self._subs.append(bus.subscribe(TOPICS.CAMERA_INFO, self._on_camera_info))
        self._subs.append(bus.subscribe(TOPICS.TF_STATIC, self._on_tf_static))
        self._subs.append(bus.subscribe(TOPICS.PLAN, self._on_plan))
        key = f"/{self.robot}/plan"
        self._annotations = ImageAnnotationsChannel(f"{key}/annotations")
        self._scene = SceneUpdateChannel(f"{key}/scene")
        self.plans = 0

    def _channel(self, topic: Topic) -> foxglove.Channel:
        name = "/" + topic.key(self.robot)
        ch = self._channels.get(name)
        if ch is None:
            schema = foxglove.Schema(name=topic.typename, encoding="ros2msg", data=msgdef(topic.typename).encode())
            ch = self._channels[name] = foxglove.Channel(name, schema=schema, message_encoding="cdr")
        return ch

    def _forward(self, topic: Topic, data: bytes) -> None:
        self._channel(topic).log(data)

    def _on_odom(self, message: Any) -> None:
        self._channel(TF).log(serialize(odom_tf_message(message), TF.typename))

    def _on_camera_info(self, message: Any) -> None:
        self._camera_info = message

    def _on_tf_static(self, message: Any) -> None:
        self._tf_static = message

    def _on_plan(self, message: Any) -> None:
        view = plan_view(message)
        self._scene.log(plan_scene(view))
        if self._camera_info is not None and self._tf_static is not None:
            camera = camera_model_from_info(self._camera_info, self._tf_static)
            self._annotations.log(plan_annotations(view, camera))
        self.plans += 1

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.close() if hasattr(sub, "close") else sub.undeclare()
            except Exception:  # noqa: BLE001 - the bus may be closed already
                pass
        if self._relay is not None:
            self._relay.close()
        self._server.stop()


class _TokenRelay:
    """A WebSocket relay on ``host`` that admits only upgrades carrying the token
    and pipes each admitted connection to the SDK's server on loopback."""

    def __init__(self, *, host: str, port: int, inner_port: int, token: str):
        self._token = token.encode()
        self._inner = f"ws://127.0.0.1:{inner_port}"
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop: asyncio.Future | None = None
        self.port = port
        self._thread = threading.Thread(target=self._run, args=(host, port), name="foxglove-relay", daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError(f"the Foxglove relay did not start on {host}:{port}")

    def _admit(self, connection: Any, request: Any) -> Any:
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query)
        offered = (query.get("token") or [""])[0]
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            offered = offered or auth[len("Bearer ") :]
        if not hmac.compare_digest(offered.encode(), self._token):
            return connection.respond(401, "a token is required (?token=...)\n")
        return None

    async def _pipe(self, client: Any) -> None:
        from websockets.asyncio.client import connect

        async with connect(self._inner, subprotocols=[client.subprotocol], max_size=None) as inner:

            async def copy(src: Any, dst: Any) -> None:
                async for message in src:
                    await dst.send(message)

            tasks = [asyncio.ensure_future(copy(client, inner)), asyncio.ensure_future(copy(inner, client))]
            _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()

    def _run(self, host: str, port: int) -> None:
        from websockets.asyncio.server import serve

        async def main() -> None:
            self._stop = self._loop.create_future()
            async with serve(
                self._pipe, host, port, subprotocols=list(SUBPROTOCOLS), process_request=self._admit, max_size=None
            ) as server:
                self.port = server.sockets[0].getsockname()[1]
                self._ready.set()
                await self._stop

        self._loop.run_until_complete(main())

    def close(self) -> None:
        if self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set_result, None)
        self._thread.join(5)
