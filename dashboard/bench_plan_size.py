"""`cropnav bench plan-size`: the bytes one plan costs on the bus and on the page.

One real planning step (``planner.plan`` with a shipped model on the shipped
sample frame, K = 1024, H = 10 by default), then the plan as the agent
publishes it (``wire.plan_message``, CDR), and as the dashboard sends it to
every page twice a second: the binary plan message
(:func:`dashboard.overlay.plan_payload`) beside the JSON form it replaced
(the same fields, the arrays base64 in JSON: :func:`json_form`).
"""

from __future__ import annotations

import base64
import json
from typing import Any

__all__ = ["json_form", "measure", "main"]

PLAN = "cropnav_msgs/msg/Plan"


def json_form(message: bytes) -> dict[str, Any]:
    """The JSON plan message the page was sent before the binary one, from a
    binary plan message: its header's fields, each array base64 of the same
    bytes, the pixels as {k, n, px}. Its size is the old payload's, byte for byte."""
    from .overlay import decode_plan

    header, arrays = decode_plan(message)
    out = {k: v for k, v in header.items() if k not in ("buffers", "pixels")}
    for name in ("costs", "total", "bump_max", "command0"):
        out[name] = base64.b64encode(arrays[name].tobytes()).decode("ascii")
    p = header["pixels"]
    out["pixels"] = None if p is None else {**p, "px": base64.b64encode(arrays["pixels"].tobytes()).decode("ascii")}
    return out


def measure(model: str = "crop_lstm", *, samples: int = 1024, horizon: int = 10, seed: int = 0) -> dict[str, int]:
    """Bytes of one plan: ``bus`` (the CDR Plan message), ``json`` (the page's old
    JSON form) and ``binary`` (the page's binary plan message)."""
    from cropnav.planner import load_frame, load_model, plan
    from cropnav.robot_agent.wire import plan_message, plan_view, serialize

    from .overlay import plan_payload

    frame = load_frame()
    m = load_model(model)
    p = plan(
        m,
        rgb=frame.rgb,
        depth=frame.depth,
        state=frame.state,
        goal=frame.goal,
        samples=samples,
        horizon=horizon,
        seed=seed,
    )
    tr = p.trajectories
    msg = plan_message(
        t=frame.stamp,
        model=model,
        dt=tr.dt,
        positions=tr.positions,
        orientations=tr.rpy,
        bumpiness=tr.bumpiness,
        commands=tr.commands,
        cost_names=p.cost_names,
        costs=p.costs,
        chosen=p.chosen,
        goal=p.goal.tolist(),
        latency=p.latency,
    )
    binary = plan_payload(plan_view(msg), frame.camera)
    return {
        "bus": len(serialize(msg, PLAN)),
        "json": len(json.dumps(json_form(binary), separators=(",", ":"))),
        "binary": len(binary),
    }


def main(argv: list[str] | None = None) -> int:
    from cropnav.planner.cli_args import ArgumentParser, nonnegative_int, positive_int

    ap = ArgumentParser(prog="cropnav bench plan-size", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="crop_lstm", help="a shipped model name, a .pt file, or bicycle")
    ap.add_argument("--samples", "-K", type=positive_int, default=1024, help="K, sampled command sequences")
    ap.add_argument("--horizon", type=positive_int, default=10, help="H, steps of 0.3 s")
    ap.add_argument("--seed", type=nonnegative_int, default=0, help="the sampler's seed")
    args = ap.parse_args(argv)
    sizes = measure(args.model, samples=args.samples, horizon=args.horizon, seed=args.seed)
    print(f"one plan, K = {args.samples}, H = {args.horizon}, {args.model} on the shipped sample frame:")
    print(f"  bus Plan message (CDR)           {sizes['bus']:7d} bytes")
    print(f"  page plan, old JSON (base64)     {sizes['json']:7d} bytes")
    print(f"  page plan, binary message        {sizes['binary']:7d} bytes")
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav bench plan-size"))
