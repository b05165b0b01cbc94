"""``cropnav bench plan``: how long one plan takes: encode the image once, roll out K action sequences.

``cropnav bench plan`` (or ``python -m planner.bench_plan``) prints, for
each model and K, the encode time and the rollout time of the planner's
path (``plan_rollout``: planner.models.fast for Crop-LSTM and BADGR) beside
the reference rollout (``rollout``, Algorithm 1 as written, the path before
planner.models.fast), timed alternately in the same process so that their
ratio holds on a busy machine, and the largest difference between their
predictions; then the ratio of image-domain to feature-map cropping (the
paper reports 1.745x on its hardware) and, with ``--train-batch``, one
training step (forward, backward, AdamW) per model. ``--budget`` runs
anytime planning instead: whole plan steps with a time budget, beside plans
at a fixed K, under 0, 1 and 2 busy-loop processes, and prints the K that
fitted. ``--step`` times whole plan steps instead (sampling, encoder,
rollout, cost, argmin, update: :func:`planner.planning.plan_step`) per model
and K, ``bicycle`` among the models allowed. ``--floor`` adds, per model and
K, the plan's matrix-product arithmetic (counted by torch's FlopCounterMode)
over this machine's float32 product rate on the same threads: the time the
products alone need, however the rest were fused away. Weights are random unless
``--weights`` is given: timing does not depend on them.
"""

from __future__ import annotations

import functools
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from .bicycle import KinematicBicycle
from .geometry import CameraModel, mount_transform
from .models import MODELS, DynamicsModel, build_model, load_model
from .planning import SampleBudget, plan_step, torch_threads
from .sampler import SamplerConfig, make_sampler

__all__ = [
    "time_plan",
    "time_plan_step",
    "time_parts",
    "time_train_step",
    "plan_flops",
    "sgemm_rate",
    "time_budget",
    "busy_loops",
    "main",
    "default_camera",
]


def default_camera() -> CameraModel:
    """A Zed2-like 336x188 camera on the robot, for timing when no model file is given."""
    fx = 336 / 2 / np.tan(np.radians(45))
    return CameraModel(
        width=336,
        height=188,
        fx=fx,
        fy=fx,
        cx=167.5,
        cy=93.5,
        T_base_camera=mount_transform(xyz=(0.25, 0.0, 0.45), rpy=(0.0, np.radians(12), 0.0)),
    )


def _timed(fn, *, repeats: int, slow: float) -> tuple[float, float]:
    """(median, min) seconds of fn() after one warm-up; a warm-up slower than ``slow`` s is the measurement.

    Both, because the CPUs here are shared: the minimum is what the code can
    do, the median what a run got.
    """
    return _timed_pair([fn], repeats=repeats, slow=slow)[0]


def _timed_pair(fns, *, repeats: int, slow: float) -> list[tuple[float, float]]:
    """:func:`_timed` of several functions, run in turn in each repeat (the same load for each)."""
    firsts = []
    for fn in fns:
        t0 = time.perf_counter()
        fn()
        firsts.append(time.perf_counter() - t0)
    if max(firsts) > slow:
        return [(f, f) for f in firsts]
    ts: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, t in zip(fns, ts):
            t0 = time.perf_counter()
            fn()
            t.append(time.perf_counter() - t0)
    return [(statistics.median(t), min(t)) for t in ts]


def has_fast_path(model) -> bool:
    """Whether the model's plan_rollout is its own (planner.models.fast), not rollout itself."""
    return type(model).plan_rollout is not DynamicsModel.plan_rollout


def _max_diff(a, b) -> float:
    fields = ("dp", "dr", "bump", "positions", "rotations")
    return max(float((getattr(a, f) - getattr(b, f)).abs().max()) for f in fields)


@torch.inference_mode()
def time_plan(
    model, *, ks: Sequence[int], horizon: int = 10, repeats: int = 3, slow: float = 3.0, reference: bool = True
) -> list[dict]:
    """For each K: encode (B = 1) and the planner's rollout (``plan_ms``, ``plan_min_ms``); with
    ``reference``, also the reference rollout timed alternately (``ref_*``) and the largest
    difference of their predictions."""
    model.eval()
    c = model.config
    g = torch.Generator().manual_seed(0)
    image = torch.randn(1, 4, c.image_height, c.image_width, generator=g)
    state = torch.zeros(1, c.state_dim)
    two = reference and has_fast_path(model)

    def encode_1():  # as plan_step runs it
        with torch_threads(1):
            return model.encode(image, state)

    fns: list[Callable[[], Any]] = [encode_1] + ([lambda: model.encode(image, state)] if two else [])
    res = _timed_pair(fns, repeats=repeats, slow=slow)
    (t_enc, t_enc_min), (t_enc_ref, t_enc_ref_min) = res[0], res[-1]
    enc = model.encode(image, state)
    rows = []
    for k in ks:
        actions = torch.rand(k, horizon, 2, generator=g) * torch.tensor([2.0, 0.8]) - torch.tensor([0.0, 0.4])
        fns = [functools.partial(model.plan_rollout, enc, actions)]
        if two:
            fns.append(functools.partial(model.rollout, enc, actions))
        res = _timed_pair(fns, repeats=repeats, slow=slow)
        (t_roll, t_roll_min), (t_ref, t_ref_min) = res[0], res[-1]
        row = {
            "model": model.name,
            "K": int(k),
            "encode_ms": t_enc * 1e3,
            "rollout_ms": t_roll * 1e3,
            "plan_ms": (t_enc + t_roll) * 1e3,
            "plan_min_ms": (t_enc_min + t_roll_min) * 1e3,
            "ref_encode_ms": t_enc_ref * 1e3,
            "ref_rollout_ms": t_ref * 1e3,
            "ref_plan_ms": (t_enc_ref + t_ref) * 1e3,
            "ref_plan_min_ms": (t_enc_ref_min + t_ref_min) * 1e3,
            "speedup": (t_enc_ref + t_ref) / (t_enc + t_roll),
            "max_abs_diff": 0.0,
        }
        if two:
            row["max_abs_diff"] = _max_diff(model.rollout(enc, actions), model.plan_rollout(enc, actions))
        rows.append(row)
    return rows


# --- the arithmetic floor: what the products alone need on this machine -------------------------


@torch.inference_mode()
def plan_flops(model, *, k: int, horizon: int = 10) -> tuple[int, int]:
    """(encode, plan_rollout) floating-point operations of one plan at K = ``k``, products and
    convolutions only (torch.utils.flop_counter: mm, addmm, bmm, baddbmm, convolution).

    Counted on one thread: the counter is a dispatch mode of the calling
    thread, and one thread makes :func:`planner.models.fast.split_rollout`
    run every part there (the arithmetic does not depend on the split)."""
    from torch.utils.flop_counter import FlopCounterMode

    model.eval()
    c = model.config
    image = torch.zeros(1, 4, c.image_height, c.image_width)
    state = torch.zeros(1, c.state_dim)
    actions = torch.zeros(k, horizon, 2)
    with torch_threads(1):
        with FlopCounterMode(display=False) as enc_count:
            enc = model.encode(image, state)
        with FlopCounterMode(display=False) as roll_count:
            model.plan_rollout(enc, actions)
    return int(enc_count.get_total_flops()), int(roll_count.get_total_flops())


def sgemm_rate(*, threads: int, rows: int = 512, inner: int = 225, cols: int = 512, seconds: float = 0.5) -> float:
    """float32 FLOP/s of ``threads`` threads each multiplying (rows, inner) x (inner, cols) on one
    core, as the planner's rollout splits its samples (defaults: a Crop-LSTM cell's gate product
    for 512 samples)."""
    from concurrent.futures import ThreadPoolExecutor

    def work(_):
        with torch_threads(1):
            a, b = torch.randn(rows, inner), torch.randn(inner, cols)
            out = torch.empty(rows, cols)
            for _ in range(3):
                torch.mm(a, b, out=out)
            n, t0 = 0, time.perf_counter()
            while time.perf_counter() - t0 < seconds:
                torch.mm(a, b, out=out)
                n += 1
            return 2.0 * rows * inner * cols * n / (time.perf_counter() - t0)

    with ThreadPoolExecutor(max_workers=threads) as pool:
        return float(sum(pool.map(work, range(threads))))


def _main_floor(args, models, results) -> None:
    threads = torch.get_num_threads()
    rate1 = sgemm_rate(threads=1)
    rate = sgemm_rate(threads=threads)
    print(
        f"\narithmetic floor: matrix products of one plan (encode on one thread, the rollout on {threads}) "
        f"at this machine's float32 product rate ({rate1 / 1e9:.0f} GFLOP/s on one thread, "
        f"{rate / 1e9:.0f} on {threads}), against the median plan above"
    )
    print(
        f"{'model':22s} {'K':>5s} {'encode GFLOP':>12s} {'rollout GFLOP':>13s} {'floor ms':>9s} "
        f"{'plan ms':>8s} {'floor/plan':>10s}"
    )
    for label, m in models:
        if not has_fast_path(m):  # the floor is the planner's path's; crop_image plans by the reference
            continue
        for k in args.ks:
            enc, roll = plan_flops(m, k=k, horizon=args.horizon)
            floor_ms = (enc / rate1 + roll / rate) * 1e3
            plan_ms = next((r["plan_ms"] for r in results["plans"] if r["model"] == label and r["K"] == k), None)
            results.setdefault("floor", []).append(
                {
                    "model": label,
                    "K": k,
                    "encode_flop": enc,
                    "rollout_flop": roll,
                    "sgemm_flops_1": rate1,
                    "sgemm_flops": rate,
                    "floor_ms": floor_ms,
                    "plan_ms": plan_ms,
                }
            )
            share = f"{floor_ms / plan_ms:9.0%}" if plan_ms else f"{'-':>9s}"
            print(
                f"{label:22s} {k:5d} {enc / 1e9:12.3f} {roll / 1e9:13.3f} {floor_ms:9.1f} "
                f"{plan_ms if plan_ms else float('nan'):8.1f} {share:>10s}",
                flush=True,
            )


# --- where the time goes: each idea of planner.models.fast beside what it replaced -------------


@torch.inference_mode()
def time_parts(model, *, k: int = 1024, repeats: int = 20) -> list[dict]:
    """One Crop-LSTM step's parts at K = ``k``, the reference's way and planner.models.fast's, timed
    alternately (ms per step; a rollout is H steps), and the whole rollout on OpenMP threads
    (``fast.crop_lstm_rollout`` as is) against split_rollout's threads over the samples."""
    from .geometry import so3_exp_torch
    from .models import fast

    model.eval()
    c = model.config
    g = torch.Generator().manual_seed(0)
    image = torch.randn(1, 4, c.image_height, c.image_width, generator=g)
    enc = model.encode(image, torch.zeros(1, c.state_dim))
    actions = torch.rand(k, c.horizon, 2, generator=g) * torch.tensor([2.0, 0.8]) - torch.tensor([0.0, 0.4])
    P = torch.rand(k, 3, generator=g) * torch.tensor([3.0, 2.0, 0.1]) - torch.tensor([0.0, 1.0, 0.05])
    R = so3_exp_torch(torch.randn(k, 3, generator=g) * 0.1)
    hid, ea, ec = c.hidden, c.action_embed, c.crop_embed
    s = enc["state_embed"].expand(k, -1)
    h, cs = enc["h_pos"].expand(k, -1).contiguous(), enc["c_pos"].expand(k, -1).contiguous()
    a = model.action_fc(model.norm_actions(actions[:, 0]))
    crop = fast.FeatureCrop(model, enc["fmap"][0])
    out = torch.empty(ec, k)
    w_ih, w_hh, b = fast.lstm_weights(model.cell_pos)
    parts = [(w_ih[:, : ea + ec], w_hh, b), fast.lstm_weights(model.cell_bump)[:2] + (b,)]
    parts[1] = (parts[1][0][:, : ea + ec], parts[1][1], b)
    cells = fast.LSTMCells(parts, k, 1)
    cells.x.normal_(generator=g).mul_(0.5)
    cells.x[:, hid + ea + ec] = 1.0
    c_fm = torch.randn(2, hid, k, generator=g) * 0.5
    w1, b1, w2, b2 = fast._pose_heads(model)

    def ref_cells():
        x = torch.cat([a, model.crop(enc, P, R)[0], s], dim=-1)
        model.cell_pos(x, (h, cs))
        model.cell_bump(x, (h, cs))

    def ref_heads():
        model.denorm_pose(torch.cat([model.head_dp(h), model.head_dr(h)], dim=-1))
        model.denorm_bump(model.head_bump(h))

    def fast_heads():
        torch.addmm(b2, w2, torch.addmm(b1, w1, cells.outputs(0)[0]).clamp_min_(0.0))
        fast._bump_head(model, cells.outputs(1))

    x_ref = torch.cat([a, model.crop(enc, P, R)[0], s], dim=-1)
    cases = [
        (
            "crop: roi_align + crop_fc -> tent weights x folded table",
            lambda: model.crop(enc, P, R),
            lambda: crop(P, R, out=out),
        ),
        (
            "two LSTM cells: nn.LSTMCell x2 on [a, crop, s] -> one sigmoid, shared buffer",
            lambda: (model.cell_pos(x_ref, (h, cs)), model.cell_bump(x_ref, (h, cs))),
            lambda: cells.step(0, c_fm),
        ),
        ("heads: three MLPs + denormalise -> stacked, folded", ref_heads, fast_heads),
        ("one step, all of the above", ref_cells, lambda: (crop(P, R, out=out), cells.step(0, c_fm), fast_heads())),
    ]
    rows = []
    for label, ref, new in cases:
        (t_new, t_new_min), (t_ref, t_ref_min) = _timed_pair([new, ref], repeats=repeats, slow=5.0)
        rows.append(
            {
                "part": label,
                "ref_ms": t_ref * 1e3,
                "ref_min_ms": t_ref_min * 1e3,
                "fast_ms": t_new * 1e3,
                "fast_min_ms": t_new_min * 1e3,
            }
        )
    threads = torch.get_num_threads()
    if threads > 1:
        (t_split, t_split_min), (t_omp, t_omp_min) = _timed_pair(
            [
                lambda: fast.split_rollout(fast.crop_lstm_rollout, model, enc, actions),
                lambda: fast.crop_lstm_rollout(model, enc, actions),
            ],
            repeats=max(3, repeats // 4),
            slow=5.0,
        )
        rows.append(
            {
                "part": f"whole rollout: {threads} OpenMP threads per operation -> threads over the samples",
                "ref_ms": t_omp * 1e3,
                "ref_min_ms": t_omp_min * 1e3,
                "fast_ms": t_split * 1e3,
                "fast_min_ms": t_split_min * 1e3,
            }
        )
    return rows


# --- anytime planning under load ---------------------------------------------------------

_BUSY = "import sys, time\nend = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < end:\n    pass\n"


class busy_loops:
    """``n`` processes that spin a CPU each, for at most ``seconds``; stopped on leaving the block."""

    def __init__(self, n: int, *, seconds: float = 300.0):
        self.n, self.seconds = int(n), float(seconds)
        self.procs: list[subprocess.Popen] = []

    def __enter__(self):
        self.procs = [subprocess.Popen([sys.executable, "-c", _BUSY, str(self.seconds)]) for _ in range(self.n)]
        time.sleep(0.3 if self.n else 0.0)  # running before the first plan
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self.procs = []


@torch.inference_mode()
def time_budget(
    model, *, budget: float, max_samples: int = 1024, plans: int = 12, horizon: int = 10, min_samples: int = 64
) -> dict:
    """Whole plan steps (planner.planning.plan_step, MPPI) with a :class:`SampleBudget`, after
    ``plans`` at a fixed K = ``max_samples`` on the reference rollout (the planner before
    planner.models.fast: encode and rollout on every thread) and as many on the planner's path."""
    model.eval()
    c = model.config
    image = torch.randn(1, 4, c.image_height, c.image_width, generator=torch.Generator().manual_seed(0))
    state = np.zeros(c.state_dim, np.float32)
    state[0] = 1.0
    goal = np.array([15.0, 2.0, 0.0])
    cfg = SamplerConfig(num_samples=int(max_samples), horizon=horizon)

    class _Reference:  # the model, planned with its reference rollout
        def __init__(self, m):
            self.encode, self.rollout = m.encode, m.rollout

    fixed: list[float] = []
    fixed_fast: list[float] = []
    ks: list[int] = []
    lat: list[float] = []
    for m, times in ((_Reference(model), fixed), (model, fixed_fast)):
        smp = make_sampler("mppi", cfg)
        for i in range(plans + 1):
            out = plan_step(m, image=image, state=state, goal=goal, sampler=smp)
            if i:
                times.append(out.latency)
    b = SampleBudget(seconds=budget, max_samples=int(max_samples), min_samples=min_samples)
    smp = make_sampler("mppi", cfg)
    plan_step(model, image=image, state=state, goal=goal, sampler=smp, budget=b)  # the first knows no cost yet
    for _ in range(plans):
        out = plan_step(model, image=image, state=state, goal=goal, sampler=smp, budget=b)
        ks.append(out.num_samples)
        lat.append(out.latency)
    return {
        "model": model.name,
        "budget_ms": budget * 1e3,
        "fixed_K": int(max_samples),
        "fixed_median_ms": statistics.median(fixed) * 1e3,
        "fixed_max_ms": max(fixed) * 1e3,
        "fixed_fast_median_ms": statistics.median(fixed_fast) * 1e3,
        "fixed_fast_max_ms": max(fixed_fast) * 1e3,
        "K_median": statistics.median(ks),
        "K_min": min(ks),
        "K_max": max(ks),
        "median_ms": statistics.median(lat) * 1e3,
        "max_ms": max(lat) * 1e3,
        "over_budget": sum(t > budget for t in lat),
        "plans": len(lat),
    }


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def time_train_step(model, *, batch: int, horizon: int = 10, repeats: int = 3) -> float:
    """Seconds per optimisation step (forward + backward + AdamW) on a random batch."""
    model.train()
    c = model.config
    g = torch.Generator().manual_seed(0)
    image = torch.randn(batch, 4, c.image_height, c.image_width, generator=g)
    state = torch.randn(batch, c.state_dim, generator=g) * 0.1
    actions = torch.rand(batch, horizon, 2, generator=g)
    target = torch.randn(batch, horizon, 7, generator=g) * 0.1
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step():
        p = model(image, state, actions)
        out = torch.cat([p.dp, p.dr, p.bump[..., None]], dim=-1)
        loss = ((out - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    return _timed(step, repeats=repeats, slow=30.0)[0]


def time_plan_step(
    model: Any,
    *,
    ks: Sequence[int],
    horizon: int = 10,
    repeats: int = 5,
    sampler: str = "mppi",
    image: torch.Tensor | None = None,
) -> list[dict]:
    """Median and min seconds of :func:`planner.planning.plan_step` (after a warm-up) for each K."""
    rows = []
    c = getattr(model, "config", None)
    if image is None and getattr(model, "needs_image", True):
        assert c is not None, "a model that needs an image has a config with its size"
        image = torch.randn(1, 4, c.image_height, c.image_width, generator=torch.Generator().manual_seed(0))
    state = np.zeros(8, np.float32)
    state[0] = 1.0
    goal = np.array([15.0, 2.0, 0.0])
    for k in ks:
        smp = make_sampler(sampler, SamplerConfig(num_samples=int(k), horizon=horizon))
        plan_step(model, image=image, state=state, goal=goal, sampler=smp)  # warm-up (and MPPI's first draw)
        outs = [plan_step(model, image=image, state=state, goal=goal, sampler=smp) for _ in range(repeats)]
        lat = [o.latency for o in outs]
        parts = {key: statistics.median(o.timings[key] for o in outs) for key in outs[0].timings}
        rows.append(
            {
                "K": int(k),
                "median_ms": statistics.median(lat) * 1e3,
                "min_ms": min(lat) * 1e3,
                **{f"{key}_ms": v * 1e3 for key, v in parts.items()},
            }
        )
    return rows


def _main_step(args, models) -> int:
    print(f"{torch.get_num_threads()} threads, H={args.horizon}, sampler {args.sampler}")
    print(
        f"{'model':28s} {'K':>6s} {'median ms':>10s} {'min ms':>8s} {'sample':>7s} {'encode':>7s} "
        f"{'rollout':>8s} {'cost':>6s}"
    )
    results: dict[str, Any] = {"steps": []}
    for label, model in models:
        model.eval()
        for r in time_plan_step(model, ks=args.ks, horizon=args.horizon, repeats=args.repeats, sampler=args.sampler):
            results["steps"].append({"model": label, **r})
            print(
                f"{label[-28:]:28s} {r['K']:6d} {r['median_ms']:10.1f} {r['min_ms']:8.1f} {r['sample_ms']:7.1f} "
                f"{r['encode_ms']:7.1f} {r['rollout_ms']:8.1f} {r['cost_ms']:6.1f}",
                flush=True,
            )
    _write(args.json, results)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from .cli_args import ArgumentParser, key_values, nonnegative_int, positive_float, positive_int, usage_error

    p = ArgumentParser(prog="cropnav bench plan", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--models",
        nargs="+",
        default=list(MODELS),
        choices=[*MODELS, "bicycle"],
        help="models to time (bicycle: the kinematic bicycle, with --step only)",
    )
    p.add_argument("--weights", nargs="*", default=[], help="model files to time instead of fresh models")
    p.add_argument("--ks", type=positive_int, nargs="+", default=[256, 1024, 4096])
    p.add_argument("--horizon", type=positive_int, default=10)
    p.add_argument("--threads", type=nonnegative_int, default=2, help="torch CPU threads (0 = leave torch's default)")
    p.add_argument("--repeats", type=positive_int, default=5)
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:1, ...")
    p.add_argument(
        "--set",
        dest="overrides",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="config fields for fresh models, e.g. image_width=168 image_height=94",
    )
    p.add_argument(
        "--raw-channels",
        action="store_true",
        help="also time Crop-LSTM without the 1x1 channel reduction (576 channels)",
    )
    p.add_argument(
        "--train-batch", type=nonnegative_int, default=0, help="also time one training step at this batch size"
    )
    p.add_argument(
        "--budget",
        type=positive_float,
        nargs="?",
        const=0.15,
        default=None,
        metavar="SECONDS",
        help="anytime planning instead: K achieved within this budget per plan (default 0.15 s, "
        "the agent's 0.3 of its 0.5 s period) under --busy busy-loop processes, at most the "
        "largest --ks",
    )
    p.add_argument(
        "--busy", type=nonnegative_int, nargs="+", default=[0, 1, 2], help="busy-loop processes beside --budget"
    )
    p.add_argument("--plans", type=positive_int, default=12, help="plans per case with --budget")
    p.add_argument(
        "--parts",
        action="store_true",
        help="also time each part of a Crop-LSTM step, the reference's way beside planner.models.fast's",
    )
    p.add_argument(
        "--step",
        action="store_true",
        help="time whole plan steps instead (sample, encode, rollout, cost, argmin, update) per model and K",
    )
    p.add_argument(
        "--floor",
        action="store_true",
        help="also print each plan's matrix-product arithmetic and the time it needs at this machine's "
        "float32 product rate",
    )
    p.add_argument("--sampler", default="mppi", choices=("mppi", "random"), help="the sampler of --step")
    p.add_argument("--json", default=None, help="write the results here too")
    args = p.parse_args(argv)
    if "bicycle" in args.models and not args.step and not args.weights:
        p.error("--models bicycle needs --step")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        overrides = key_values(args.overrides)
    except ValueError as exc:
        return usage_error(p.prog, f"--set: {exc} (e.g. image_width=168)")
    try:
        device = torch.device(args.device)
        torch.empty(0, device=device)
    except (RuntimeError, AssertionError) as exc:
        return usage_error(p.prog, f"--device {args.device!r}: {exc}")

    models: list[tuple[str, Any]] = []
    if args.weights:
        models = [(os.path.basename(w), load_model(w, map_location=device)) for w in args.weights]
    else:
        for name in args.models:
            torch.manual_seed(0)
            if name == "bicycle":
                models.append((name, KinematicBicycle()))
                continue
            models.append((name, build_model(name, camera=default_camera(), **overrides).to(device)))
        if args.raw_channels and "crop_lstm" in args.models:
            torch.manual_seed(0)
            models.append(
                (
                    "crop_lstm[576ch]",
                    build_model("crop_lstm", camera=default_camera(), **{**overrides, "crop_channels": 576}).to(device),
                )
            )

    if args.step:
        return _main_step(args, models)
    cfg = models[0][1].config
    print(
        f"device {device}, {torch.get_num_threads()} threads, input {cfg.image_width}x{cfg.image_height}, "
        f"H={args.horizon}, load average {_load()}"
    )
    results: dict[str, Any] = {"plans": [], "train_steps": [], "budget": []}
    if args.budget is not None:
        return _main_budget(args, models, results)
    print(
        "planner: encode on one thread + plan_rollout (planner.models.fast where the model has it), as "
        "plan_step runs them; reference (ref): encode + rollout on all threads, the path before; "
        "timed alternately; median ms (min)"
    )
    print(
        f"{'model':22s} {'K':>5s} {'encode':>7s} {'rollout':>8s} {'plan':>15s} {'ref encode':>10s} "
        f"{'ref rollout':>11s} {'ref plan':>15s} {'ref/plan':>8s} {'max diff':>8s}"
    )
    plan = {}
    for label, m in models:
        for r in time_plan(m, ks=args.ks, horizon=args.horizon, repeats=args.repeats):
            r["model"] = label
            results["plans"].append(r)
            plan[(m.name, r["K"])] = r["plan_ms"]
            print(
                f"{label:22s} {r['K']:5d} {r['encode_ms']:7.1f} {r['rollout_ms']:8.1f} "
                f"{r['plan_ms']:8.1f} ({r['plan_min_ms']:5.1f}) {r['ref_encode_ms']:10.1f} "
                f"{r['ref_rollout_ms']:11.1f} "
                f"{r['ref_plan_ms']:8.1f} ({r['ref_plan_min_ms']:5.1f}) {r['speedup']:7.2f}x "
                f"{r['max_abs_diff']:8.1e}",
                flush=True,
            )
    print(f"load average {_load()}")
    if args.floor:
        _main_floor(args, models, results)
    if args.parts:
        for label, m in models:
            if m.name != "crop_lstm":
                continue
            k = 1024 if 1024 in args.ks else max(args.ks)
            print(f"\n{label}, K = {k}, one step (a rollout is H of them), reference -> fast, median ms (min):")
            for r in time_parts(m, k=k):
                results.setdefault("parts", []).append({"model": label, "K": k, **r})
                print(
                    f"  {r['part']:84s} {r['ref_ms']:7.2f} ({r['ref_min_ms']:6.2f}) -> "
                    f"{r['fast_ms']:7.2f} ({r['fast_min_ms']:6.2f})  {r['ref_ms'] / r['fast_ms']:5.2f}x",
                    flush=True,
                )
        print(f"load average {_load()}")
    if ("crop_image", args.ks[0]) in plan and ("crop_lstm", args.ks[0]) in plan:
        print("\nimage-domain / feature-map cropping, median plan time (paper: 1.745x):")
        for k in args.ks:
            ratio = plan[("crop_image", k)] / plan[("crop_lstm", k)]
            results.setdefault("ratio_crop_image_over_crop_lstm", {})[str(k)] = ratio
            print(f"  K={k:5d}: {ratio:6.1f}x")
    if args.train_batch:
        print(f"\ntraining step, batch {args.train_batch} (forward + backward + AdamW):")
        for label, m in models:
            t = time_train_step(m, batch=args.train_batch, horizon=args.horizon, repeats=args.repeats)
            results["train_steps"].append({"model": label, "batch": args.train_batch, "step_ms": t * 1e3})
            print(f"  {label:24s} {t * 1e3:8.0f} ms/step  ({t * 1e3 / args.train_batch:5.1f} ms/sample)", flush=True)
    _write(args.json, results)
    return 0


def _main_budget(args, models, results) -> int:
    k = max(args.ks)
    print(
        f"anytime planning: whole plan steps (encode, MPPI sampling, rollout, cost) within "
        f"{args.budget * 1e3:.0f} ms, K at most {k}, {args.plans} plans each after a first; before them, "
        f"as many at a fixed K = {k}: the reference path (ref, encode + rollout on every thread, before "
        f"planner.models.fast), then the planner's; median ms (max)"
    )
    print(
        f"{'model':22s} {'busy':>4s} {'ref fixed K':>14s} {'fixed K':>14s} {'anytime K (min-max)':>20s} "
        f"{'anytime ms':>13s} {'over':>5s}  load"
    )
    for label, m in models:
        for n in args.busy:
            with busy_loops(n):
                r = time_budget(m, budget=args.budget, max_samples=k, plans=args.plans, horizon=args.horizon)
                load = _load()
            r.update(model=label, busy=n, load=load)
            results["budget"].append(r)
            print(
                f"{label:22s} {n:4d} {r['fixed_median_ms']:7.0f} ({r['fixed_max_ms']:5.0f}) "
                f"{r['fixed_fast_median_ms']:7.1f} ({r['fixed_fast_max_ms']:4.0f}) "
                f"{r['K_median']:9.0f} ({r['K_min']:4d}-{r['K_max']:4d}) {r['median_ms']:6.1f} ({r['max_ms']:4.0f}) "
                f"{r['over_budget']:2d}/{r['plans']:<2d}  {load}",
                flush=True,
            )
    _write(args.json, results)
    return 0


def _write(path, results) -> None:
    if path:
        with open(path, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    raise SystemExit(main())
