"""The compact Plan (issue 15 item 5): the bus message and the page's plan
payload (one binary WebSocket message) at K = 1024 are a fraction of their
old size, and give the plan back within their quantisation; logs recorded
with the older layouts still read."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from cropnav.dashboard.bench_plan_size import json_form
from cropnav.dashboard.frames import decode_frame_header, encode_frame
from cropnav.dashboard.overlay import decode_plan, plan_arrays, plan_payload, plan_pixels, project_trajectories
from cropnav.robot_agent.sim.car import CarParams, camera_model
from cropnav.robot_agent.wire import plan_message, plan_view
from cropnav.robot_agent.wire._types import MSG_DIR, deserialize, serialize

PLAN = "cropnav_msgs/msg/Plan"
NAMES = ["goal", "bumpy", "ori", "z"]


def _plan(K=1024, H=10, *, seed=0, speed=(0.5, 3.0)):
    """Bicycle paths (0.3 s steps, up to 3 m/s), with noisy predictions beside them."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(*speed, K)
    steer = rng.uniform(-0.4, 0.4, (K, H))
    pos = np.zeros((K, H, 3))
    x, y, yaw = np.zeros(K), np.zeros(K), np.zeros(K)
    for h in range(H):
        yaw = yaw + v * np.tan(steer[:, h]) / 0.5 * 0.3
        x, y = x + v * np.cos(yaw) * 0.3, y + v * np.sin(yaw) * 0.3
        pos[:, h, 0], pos[:, h, 1], pos[:, h, 2] = x, y, 0.05 * np.sin(x)
    return dict(
        positions=pos,
        orientations=rng.normal(0, 0.05, (K, H, 3)),
        bumpiness=rng.gamma(2.0, 0.3, (K, H)),
        commands=np.stack([np.repeat(v[:, None], H, 1), steer], axis=-1),
        costs=rng.gamma(2.0, 3.0, (K, len(NAMES))),
    )


def _message(arrays, *, chosen=7):
    return plan_message(
        t=12.5,
        model="crop_lstm",
        dt=0.3,
        cost_names=NAMES,
        chosen=chosen,
        goal=(20.0, 1.0, 0.0),
        latency=0.05,
        **arrays,
    )


def test_the_compact_plan_round_trips_within_its_quantisation():
    a = _plan()
    msg = _message(a)
    data = serialize(msg, PLAN)
    assert len(data) <= 60_000, len(data)  # was ~390 kB as float32 arrays
    v = plan_view(deserialize(data, PLAN))
    K, H = a["bumpiness"].shape
    assert v.positions.shape == (K, H, 3) and msg.position_step == pytest.approx(0.01)
    assert np.abs(v.positions - a["positions"]).max() <= msg.position_step / 2 + 1e-9
    # bumpiness: within one step of its square root
    assert np.abs(np.sqrt(v.bumpiness) - np.sqrt(a["bumpiness"])).max() <= msg.bumpiness_step / 2 + 1e-6
    np.testing.assert_allclose(v.costs, a["costs"], rtol=1e-3)  # float16
    np.testing.assert_array_equal(v.total_cost, a["costs"].astype(np.float32).sum(axis=1))  # float32, as before
    np.testing.assert_allclose(v.commands[:, 0], a["commands"][:, 0], rtol=1e-3, atol=1e-4)
    np.testing.assert_array_equal(v.commands[7], a["commands"][7].astype(np.float32))  # the chosen one whole
    np.testing.assert_array_equal(v.orientations[7], a["orientations"][7].astype(np.float32))
    assert np.isnan(v.commands[0, 1:]).all() and np.isnan(v.orientations[0]).all()  # not carried: NaN
    assert (v.chosen, v.samples_used, v.model, v.dt) == (7, K, "crop_lstm", pytest.approx(0.3))


def test_long_steps_widen_the_position_step_and_non_finite_positions_stay_non_finite():
    a = _plan(K=32, speed=(4.0, 9.0))  # up to 2.7 m a step: beyond int8 centimetres
    a["positions"][3, 4] = np.nan
    a["positions"][5, 0] = np.inf
    a["bumpiness"][2, 2] = -0.5  # a model can predict a negative variance: it reads 0
    msg = _message(a)
    v = plan_view(deserialize(serialize(msg, PLAN), PLAN))
    assert msg.position_step > 0.01
    ok = np.isfinite(a["positions"]).all(axis=-1)
    assert np.isnan(v.positions[~ok]).all() and np.isfinite(v.positions[ok]).all()
    assert np.abs(v.positions[ok] - a["positions"][ok]).max() <= msg.position_step / 2 + 1e-9
    assert v.bumpiness[2, 2] == 0.0


def test_plans_logged_before_the_compact_layout_still_read():
    text = (MSG_DIR / "cropnav_msgs" / "msg" / "Plan.msg").read_text()
    before = text[: text.index("# --- The compact layout")]
    assert "samples_used" in before and "positions_q" not in before
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(before, PLAN))
    a = _plan(K=5, H=4)
    new = _message(a, chosen=2)
    fields = {f.name: getattr(new, f.name) for f in dataclasses.fields(store.types[PLAN])}
    fields.update(
        positions=a["positions"].astype(np.float32).ravel(),
        orientations=a["orientations"].astype(np.float32).ravel(),
        bumpiness=a["bumpiness"].astype(np.float32).ravel(),
        commands=a["commands"].astype(np.float32).ravel(),
        costs=a["costs"].astype(np.float32).ravel(),
    )
    data = bytes(store.serialize_cdr(store.types[PLAN](**fields), PLAN))
    v = plan_view(deserialize(data, PLAN))
    np.testing.assert_array_equal(v.positions, a["positions"].astype(np.float32))
    np.testing.assert_array_equal(v.commands, a["commands"].astype(np.float32))
    assert v.samples_used == 5 and v.chosen == 2 and math.isclose(v.goal[0], 20.0)


def test_the_page_payload_is_compact_and_reads_back():
    cam = camera_model(CarParams())
    a = _plan()
    v = plan_view(_message(a))
    payload = plan_payload(v, cam)
    assert isinstance(payload, bytes)
    # one binary WebSocket message: was ~115 kB of JSON lists, then ~66 kB with base64 arrays (these paths)
    assert len(payload) <= 60_000, len(payload)
    assert len(payload) < 0.8 * len(json.dumps(json_form(payload), separators=(",", ":")))
    header, arrays = decode_frame_header(payload)[0], decode_plan(payload)[1]
    assert header["type"] == "plan" and "kind" not in header  # what the page routes on: not a camera frame
    assert (header["K"], header["H"], header["chosen"], header["cost_names"]) == (1024, 10, 7, NAMES)
    json.dumps(header, allow_nan=False)
    # every buffer is named with its dtype, shape, offset and length, and they tile the payload
    end = 0
    for b in header["buffers"]:
        assert b["offset"] == end and b["length"] == arrays[b["name"]].nbytes
        assert list(arrays[b["name"]].shape) == b["shape"] and arrays[b["name"]].dtype.str == b["dtype"]
        end += b["length"]
    assert len(payload) == 4 + len(json.dumps(header, separators=(",", ":")).encode()) + end
    back = plan_arrays(payload)
    np.testing.assert_array_equal(back["total"], v.total_cost)
    np.testing.assert_allclose(back["costs"], v.costs, rtol=1e-3)
    np.testing.assert_allclose(back["bump_max"], v.bumpiness.max(axis=1), rtol=1e-3)
    np.testing.assert_allclose(back["command0"], v.commands[:, 0], rtol=1e-3, atol=1e-4)
    # the pixels are the projection, losslessly
    np.testing.assert_array_equal(plan_pixels(payload).counts, project_trajectories(cam, v.positions).counts)


def test_a_plan_before_the_camera_model_has_no_pixels_and_non_finite_numbers_read_as_nan():
    a = _plan(K=6, H=4)
    a["costs"][2, 1] = 1e6  # beyond float16: inf on the wire, not finite on the page
    v = plan_view(_message(a, chosen=1))
    payload = plan_payload(v, None, index=3)
    header, arrays = decode_plan(payload)
    assert header["pixels"] is None and "pixels" not in arrays and plan_pixels(payload) is None
    assert header["goal_px"] is None and header["index"] == 3
    back = plan_arrays(payload)
    assert np.isnan(back["costs"][2, 1]) and np.isfinite(np.delete(back["costs"].ravel(), 2 * 4 + 1)).all()
    assert back["total"].shape == (6,) and back["command0"].shape == (6, 2)
    with pytest.raises(ValueError, match="not a plan"):
        decode_plan(encode_frame({"type": "frame", "kind": "color"}, b"\xff\xd8"))


def test_bench_plan_size_prints_the_bus_json_and_binary_sizes(capsys):
    from cropnav.dashboard import bench_plan_size

    assert bench_plan_size.main(["--model", "bicycle", "--samples", "256"]) == 0
    lines = capsys.readouterr().out.splitlines()
    sizes = {}
    for key, label in (("bus", "bus Plan message (CDR)"), ("json", "old JSON"), ("binary", "binary")):
        (line,) = [x for x in lines if label in x]
        sizes[key] = int(line.split()[-2])
    assert 0 < sizes["binary"] < 0.8 * sizes["json"] and sizes["bus"] > 0, sizes
