"""``cropnav eval nav``: closed-loop point-goal trials in the simulator (the paper's Tables 2 and 3).

::

    cropnav eval nav --planner crop_lstm badgr_modified oracle bicycle \\
        --distance 15 25 45 --trials 10 5 1 --world-seed 1000 --appearance default \\
        --samples 1024 --out docs/results/nav.md

Each trial is the real agent (:class:`robot_agent.agent.Agent`, navigate
mode, no bus) on a :class:`~robot_agent.sim.SimDriver` in lockstep, in world
``world_seed + i`` for trial ``i`` (every planner drives the same worlds,
from the same start, with the same sensor noise). The goal is
``course.point_along(distance)`` sent in the robot frame at the start, as in
the paper. The planner's latency is applied as a delay: a plan computed from
the observation at t takes effect at t + latency (until then the previous
commands drive; :class:`DelayedDriver`); the measured wall time for models,
a fixed ``--oracle-latency`` for the oracle (whose seconds of simulated
rollouts are not a property of any robot).

A trial ends: ``arrived`` when the true position is within 1 m of the goal
(success); ``stuck``/``collision``/``flipped``/``off_map`` (the simulator's
terminations); ``timeout`` after distance / 0.5 m/s + 20 s (the agent's
``navigate_time_limit``); ``arrived_odometry_only`` if the agent stopped
on VIO arrival while the truth was farther than 1 m (a failure).

Reported per planner: successes per distance (Table 2), mean bumpiness
experienced (the mean over the run of the variance of the true z
acceleration in consecutive 1 s windows, (m/s^2)^2) and the distance driven
until termination (Table 3), the termination reasons, plan latency; and
every trial. The markdown goes to ``--out``, the rows to the same name
.json.

With ``--ray ADDRESS`` every trial is one Ray task (:mod:`robot_agent.ray_tasks`:
``--threads`` CPUs and ``--task-memory`` each, retried once), its row added
to the journal here as it returns; ``--record-dir`` must then be on storage
every worker sees. Trials that fail twice are named on stderr and left out
of the journal (``--resume`` runs them again); the command then exits 1.
"""

from __future__ import annotations

# torch/torchvision before any MuJoCo renderer draws (importing them afterwards crashes the process)
import cropnav.planner.models  # noqa: F401  isort: skip

import argparse
import collections
import dataclasses
import datetime
import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DelayedDriver", "DelayedPlanner", "TrialResult", "run_trial", "bumpiness_experienced", "summarize", "main"]

PLANNERS = ("crop_lstm", "badgr_modified", "oracle", "bicycle")
# what a Ray trial reserves: a simulator, its renderer and a planner (1.5-1.9 GB measured with the bicycle)
TASK_MEMORY_MB = 3072
EPS = 1e-9


# --- latency as a delay -----------------------------------------------------------------


class DelayedDriver:
    """A driver whose commands take effect no earlier than ``hold_until``.

    The agent sends a command every tick; while the planner is "still
    computing" (driver time < hold_until) the command in effect stays, and
    the latest command sent meanwhile takes over at hold_until, in the
    middle of a tick if need be. Everything else is the wrapped driver's.
    """

    def __init__(self, inner: Any):
        self.inner = inner
        self.hold_until = -math.inf
        self._pending = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    @property
    def time(self) -> float:
        return self.inner.time

    def send(self, command) -> None:
        if self.inner.time < self.hold_until - EPS:
            self._pending = command
        else:
            self._pending = None
            self.inner.send(command)

    def advance(self, seconds: float, **kw) -> list:
        inner = self.inner
        end = inner.time + float(seconds)
        out: list = []
        if self._pending is not None:
            first = min(self.hold_until, end) - inner.time
            if first > EPS:
                out += inner.advance(first, **kw)
            if inner.time >= self.hold_until - 1e-6:
                inner.send(self._pending)
                self._pending = None
        rest = end - inner.time
        if rest > EPS:
            out += inner.advance(rest, **kw)
        return out

    def reset(self, **kw) -> None:
        self.hold_until, self._pending = -math.inf, None
        self.inner.reset(**kw)


class DelayedPlanner:
    """Wraps a planner: after each plan, the driver holds the old commands for its latency."""

    def __init__(self, planner: Any, driver: DelayedDriver, *, fixed_latency: float | None = None):
        self.planner = planner
        self.driver = driver
        self.fixed_latency = fixed_latency
        self.name = planner.name
        self.period = planner.period
        self.applied: list[float] = []
        # The navigator stops by the planner's own pose when it has one (the oracle: the true pose);
        # a wrapper that hid it made the oracle stop by the VIO's (arrived_odometry_only, 1.1 m off at 45 m).
        own = getattr(planner, "arrival_pose", None)
        if own is not None:
            self.arrival_pose = own

    def reset(self) -> None:
        reset = getattr(self.planner, "reset", None)
        if callable(reset):
            reset()

    def plan(self, observation):
        result = self.planner.plan(observation)
        latency = self.fixed_latency if self.fixed_latency is not None else float(self.planner.last_latency)
        self.driver.hold_until = observation.stamp + latency
        self.applied.append(latency)
        return result


# --- one trial ------------------------------------------------------------------------------


@dataclasses.dataclass
class TrialResult:
    planner: str
    distance: float  # m, goal along the course
    world_seed: int
    trial: int
    outcome: str
    success: bool
    reason: str
    seconds: float  # simulated, in navigate
    distance_driven: float  # m, true odometer
    progress: float  # m along the course centreline at the end
    final_goal_distance: float  # m, true
    bumpiness: float  # (m/s^2)^2, mean of 1 s window variances of the true z acceleration
    straw_share: float  # share of the driving time (true speed > 0.05 m/s) with the car's centre on the straw
    plans: int
    latency_median_ms: float  # measured wall time of a plan
    latency_applied_ms: float  # the delay applied (median)
    wall_seconds: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def bumpiness_experienced(trace: dict[str, np.ndarray], t0: float, t1: float, window: float = 1.0) -> float:
    """Mean over consecutive ``window``-second windows in (t0, t1] of the variance of acc_z."""
    t, a = trace["t"], trace["acc_z"]
    sel = (t > t0 + EPS) & (t <= t1 + EPS)
    t, a = t[sel], a[sel]
    if len(a) < 2:
        return float("nan")
    n = int((t1 - t0) // window)
    if n < 1:
        return float(np.var(a))
    vs = []
    for i in range(n):
        m = (t > t0 + i * window + EPS) & (t <= t0 + (i + 1) * window + EPS)
        if m.sum() > 1:
            vs.append(float(np.var(a[m])))
    return float(np.mean(vs)) if vs else float(np.var(a))


def straw_share(
    trace: dict[str, np.ndarray], course: Any, t0: float, t1: float, *, wheelbase: float = 0.5, min_speed: float = 0.05
) -> float:
    """Share of the moving time in (t0, t1] with the car's centre (mid-wheelbase) on the straw blanket."""
    t = trace["t"]
    sel = (t > t0 + EPS) & (t <= t1 + EPS) & (np.abs(trace["speed"]) > min_speed)
    if not sel.any():
        return float("nan")
    x = trace["x"][sel] + 0.5 * wheelbase * np.cos(trace["yaw"][sel])
    y = trace["y"][sel] + 0.5 * wheelbase * np.sin(trace["yaw"][sel])
    return float(np.mean(course.beyond_straw(x, y) <= 0.0))


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % by default)."""
    if trials <= 0:
        return (float("nan"), float("nan"))
    p = successes / trials
    den = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / den
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_outcomes(rows: Sequence[dict], a: str, b: str) -> tuple[int, int, int]:
    """(trials paired, A succeeded where B failed, B succeeded where A failed) on the same distance and world."""
    ra = {(float(r["distance"]), int(r["world_seed"])): bool(r["success"]) for r in rows if r["planner"] == a}
    rb = {(float(r["distance"]), int(r["world_seed"])): bool(r["success"]) for r in rows if r["planner"] == b}
    keys = ra.keys() & rb.keys()
    return (len(keys), sum(ra[k] and not rb[k] for k in keys), sum(rb[k] and not ra[k] for k in keys))


def sign_test_p(wins: int, losses: int) -> float:
    """Two-sided exact sign (McNemar) test p-value on the discordant pairs."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def run_trial(
    sim: Any,
    planner: Any,
    *,
    planner_name: str,
    distance: float,
    trial: int,
    time_limit: float,
    fixed_latency: float | None = None,
    arrival_radius: float = 1.0,
    record_dir: Path | None = None,
) -> TrialResult:
    """One point-goal trial from the start of the sim's current world (reset here)."""
    from .agent import Agent, AgentConfig
    from .modes import Mode

    wall0 = time.perf_counter()
    seed = int(sim.world_seed)
    sim.reset(seed=seed)  # the same world, episode 0: the start pose and the same sensor noise for every planner
    drv = DelayedDriver(sim)
    delayed = DelayedPlanner(planner, drv, fixed_latency=fixed_latency)
    # The agent's own (VIO) arrival radius is half the success radius, so that the true 1 m decides
    # (VIO drifts a few cm over 15 m; at 1 m exactly a trial would end at 1.03 m true, a failure).
    cfg = AgentConfig(
        world_seed=seed,
        arrival_radius=0.5 * arrival_radius,
        navigate_time_limit=time_limit,
        max_goal_distance=max(50.0, distance + 10.0),
        record_dir=record_dir,
    )
    agent = Agent(drv, config=cfg, planner=delayed)
    if record_dir is not None:
        record_dir.mkdir(parents=True, exist_ok=True)
    try:
        agent.step()  # standing still: a camera frame and a pose arrive
        gx, gy = sim.course.point_along(float(distance))[:2]
        # the paper gives the goal in the robot frame at the start; the start pose is odom's origin
        reply = agent.set_goal((float(gx), float(gy), 0.0), frame_id="base_link")
        if not reply.ok:
            raise RuntimeError(f"goal refused: {reply.message}")
        reply = agent.set_mode("navigate")
        if not reply.ok:
            raise RuntimeError(f"navigate refused: {reply.message}")
        if record_dir is not None:  # from the first plan on; the log's mode is navigate
            agent.start_recording(f"{planner_name}_{distance:g}m_seed{seed}")
        gt0 = sim.ground_truth()
        t0 = sim.time
        outcome, reason = None, ""
        d = float(math.hypot(gt0.position[0] - gx, gt0.position[1] - gy))
        while agent.mode is Mode.NAVIGATE:
            agent.step()
            gt = sim.ground_truth()
            d = float(math.hypot(gt.position[0] - gx, gt.position[1] - gy))
            if d <= arrival_radius:
                outcome, reason = "arrived", f"arrived: {d:.2f} m from the goal (true position)"
                break
        if outcome is None:
            nav = agent.navigation
            if nav is None:
                outcome, reason = "cancelled", "navigate ended without a result"
            elif nav.outcome == "arrived":
                outcome, reason = "arrived_odometry_only", f"{nav.reason}, but the true position is {d:.2f} m away"
            else:
                outcome, reason = nav.outcome, nav.reason
        if agent.mode is Mode.NAVIGATE:
            agent.set_mode("idle")
        if agent.recorder is not None:
            agent.stop_recording(ended_by=outcome)  # the replay's log list shows how each trial ended
        gt = sim.ground_truth()
        t1 = sim.time
        lat = list(getattr(planner, "latencies", []))
        return TrialResult(
            planner=planner_name,
            distance=float(distance),
            world_seed=seed,
            trial=trial,
            outcome=outcome,
            success=outcome == "arrived",
            reason=reason,
            seconds=round(t1 - t0, 3),
            distance_driven=round(float(gt.odometer - gt0.odometer), 3),
            progress=round(float(gt.s), 3),
            final_goal_distance=round(float(math.hypot(gt.position[0] - gx, gt.position[1] - gy)), 3),
            bumpiness=round(bumpiness_experienced(sim.ground_truth_trace(), t0, t1), 5),
            straw_share=round(
                straw_share(sim.ground_truth_trace(), sim.course, t0, t1, wheelbase=float(sim.car_params.wheelbase)), 4
            ),
            plans=len(delayed.applied),
            latency_median_ms=round(statistics.median(lat) * 1e3, 2) if lat else float("nan"),
            latency_applied_ms=round(statistics.median(delayed.applied) * 1e3, 2) if delayed.applied else float("nan"),
            wall_seconds=round(time.perf_counter() - wall0, 2),
        )
    finally:
        agent.close()


# --- workers ----------------------------------------------------------------------------------

_CACHE: dict[str, Any] = {}


def _setup(opts: dict) -> None:
    import torch

    if opts["threads"]:
        torch.set_num_threads(int(opts["threads"]))


def _planner_for(name: str, opts: dict, sim: Any):
    import dataclasses as dc

    from cropnav.planner.cost import CostWeights

    from .navigation import NavigationConfig, NavigationPlanner, load_dynamics_model
    from .oracle import OraclePlanner

    # fixed K (no anytime budget): a benchmark's plans must not depend on the machine's load
    cfg = NavigationConfig(
        sampler=opts["sampler"],
        weights=CostWeights.parse(opts["cost_weights"]),
        seed=int(opts["sampler_seed"]),
        budget_share=None,
    )
    if name == "oracle":
        # the upper bound may look further ahead than the models' training horizon
        cfg.samples = dc.replace(
            cfg.samples, num_samples=int(opts["oracle_samples"]), horizon=int(opts["oracle_horizon"])
        )
        key = ("oracle", id(sim))
        if key not in _CACHE:
            _CACHE[key] = OraclePlanner(sim, config=cfg)
        return _CACHE[key]
    cfg.samples = dc.replace(cfg.samples, num_samples=int(opts["samples"]), horizon=int(opts["horizon"]))
    key = ("model", name)
    if key not in _CACHE:
        spec = opts["weights"].get(name, name)
        model = load_dynamics_model(spec, weights_dir=opts["weights_dir"], wheelbase=float(sim.car_params.wheelbase))
        planner = _CACHE[key] = NavigationPlanner(model, config=cfg, name=name)
        _warm_up(planner)
    return _CACHE[key]


def _warm_up(planner: Any) -> None:
    """Two plans on a blank input, so the first trial's latency is not torch's start-up."""
    import torch

    from cropnav.planner.planning import plan_step
    from cropnav.planner.sampler import make_sampler

    model = planner.model
    image = None
    if getattr(model, "needs_image", True):
        c = model.config
        image = torch.zeros(1, 4, c.image_height, c.image_width)
    for _ in range(2):
        plan_step(
            model,
            image=image,
            state=np.zeros(8, np.float32),
            goal=[10.0, 0.0, 0.0],
            sampler=make_sampler(planner.config.sampler, planner.config.samples),
        )


def _course_overrides(course: str, items: list[str]) -> dict:
    """``KEY=VALUE`` changes of a course family's numeric fields -> {field: value}, each of the shape of the
    field's value (a field that is None by default takes a number or a list of numbers)."""
    from cropnav.planner.cli_args import key_values

    from .sim.course import FAMILIES

    family = FAMILIES[course]
    names = {f.name for f in dataclasses.fields(family)}
    out = key_values(
        items, keys=names, expect="FIELD=VALUE with a CourseParams field (e.g. curviness=0.5)", strict=True
    )
    for key, value in out.items():
        it = f"{key}={json.dumps(value)}"
        value = out[key] = tuple(value) if isinstance(value, list) else value
        current = getattr(family, key)
        numbers = value if isinstance(value, tuple) else (value,)
        if isinstance(current, bool) or not all(type(v) in (int, float) for v in numbers):
            raise ValueError(f"{it!r}: only numeric fields can be changed here")
        if current is not None and (
            isinstance(current, tuple) != isinstance(value, tuple)
            or (isinstance(value, tuple) and len(value) != len(current))
        ):
            raise ValueError(f"{it!r}: {key} is {current!r}; give a value of that shape")
    return out


def _sim_for(seed: int, opts: dict):
    from .sim import Appearance, SimDriver, TerminationParams
    from .sim.course import FAMILIES

    sim = _CACHE.get("sim")
    if sim is None:
        appearance = Appearance.two_months_later() if opts["appearance"] == "two_months_later" else Appearance()
        terms = TerminationParams.paper() if opts["protocol"] == "paper" else TerminationParams()
        sim = _CACHE["sim"] = SimDriver(
            world_seed=seed,
            appearance=appearance,
            render=True,
            course_params=dataclasses.replace(FAMILIES[opts["course"]], **opts["course_set"]),
            termination_params=terms,
        )
    elif sim.world_seed != seed:
        sim.reset(seed=seed)
    return sim


def _close_cache() -> None:
    sim = _CACHE.pop("sim", None)
    _CACHE.clear()
    if sim is not None:
        sim.close()


def run_seed(task: tuple[int, list[tuple[str, float, int]], dict], progress=None) -> list[dict]:
    """Every (planner, distance, trial index) of one world seed, in one process."""
    seed, jobs, opts = task
    _setup(opts)
    sim = _sim_for(seed, opts)
    rows = []
    for name, distance, trial in jobs:
        planner = _planner_for(name, opts, sim)
        if hasattr(planner, "latencies"):
            planner.latencies.clear()
        limit = distance / opts["timeout_speed"] + opts["timeout_margin"]
        record = Path(opts["record_dir"]) / f"{name}_{distance:g}m_seed{seed}" if opts["record_dir"] else None
        r = run_trial(
            sim,
            planner,
            planner_name=name,
            distance=distance,
            trial=trial,
            time_limit=limit,
            fixed_latency=opts["oracle_latency"] if name == "oracle" else opts["latency"],
            record_dir=record,
        )
        rows.append(r.to_dict())
        if progress is not None:
            progress(r)
    return rows


def _ray_trial(task: tuple[int, list[tuple[str, float, int]], dict], *, emit: Any) -> list[dict]:
    """A Ray task: one trial (its worker keeps the simulator and the models for the next one)."""
    return run_seed(task)


def _ray_opts(opts: dict) -> dict:
    """The options with every path absolute: a Ray worker's cwd is not ours."""
    out = dict(opts)
    out["weights"] = {k: str(Path(v).resolve()) for k, v in opts["weights"].items()}
    for key in ("weights_dir", "record_dir"):
        if out[key]:
            out[key] = str(Path(out[key]).resolve())
    return out


def _run_on_ray(args: argparse.Namespace, tasks: list, bar: Any, add: Any) -> list:
    """Every task on Ray; ``add(rows)`` as each returns. Returns the tasks that failed twice."""
    from . import ray_tasks

    def show(s: ray_tasks.Status) -> None:
        bar.set_description_str(f"on Ray: {s}")

    items = []
    for task in tasks:
        seed, ((name, distance, _),), _ = task  # one trial per task
        items.append((f"{name} {distance:g} m seed {seed}", (task,)))
    with ray_tasks.cluster(args.ray, local_cpus=args.jobs):
        return ray_tasks.run(
            _ray_trial,
            items,
            resources=ray_tasks.Resources(cpus=max(1, args.threads), memory_mb=args.task_memory),
            on_result=lambda key, rows: add(rows),
            on_status=show,
            shared_dir=args.record_dir,
        )


# --- the report --------------------------------------------------------------------------------


def _fmt(x: float, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _rate(rs: Sequence[dict]) -> str:
    if not rs:
        return "-"
    k, n = sum(bool(r["success"]) for r in rs), len(rs)
    lo, hi = wilson_interval(k, n)
    return f"{k}/{n} ({100 * k / n:.0f} %, {100 * lo:.0f}-{100 * hi:.0f})"


def summarize(rows: Sequence[dict], planners: Sequence[str], distances: Sequence[float], *, header: str = "") -> str:
    by = collections.defaultdict(list)
    for r in rows:
        by[(r["planner"], float(r["distance"]))].append(r)
    out = [header] if header else []
    out += [
        "## Success rate (Table 2 analogue)",
        "",
        "successes/trials (rate, Wilson 95 % interval)",
        "",
        "| planner | " + " | ".join(f"{d:g} m" for d in distances) + " | all |",
        "|---|" + "---|" * (len(distances) + 1),
    ]
    for p in planners:
        cells = [_rate(by.get((p, float(d)), [])) for d in distances]
        cells.append(_rate([r for r in rows if r["planner"] == p]))
        out.append(f"| {p} | " + " | ".join(cells) + " |")

    def split(name: str) -> tuple[str, str]:
        base, _, look = name.partition(", ")
        return base, look

    # planners under the same appearance, and each planner against itself under another one
    pairs = [
        (a, b)
        for i, a in enumerate(planners)
        for b in planners[i + 1 :]
        if split(a)[1] == split(b)[1] or split(a)[0] == split(b)[0]
    ]
    if pairs:
        out += [
            "",
            "## Paired comparisons (same distance and world)",
            "",
            "| A | B | paired trials | A succeeded, B failed | B succeeded, A failed | sign test p |",
            "|---|---|---|---|---|---|",
        ]
        for a, b in pairs:
            n, wa, wb = paired_outcomes(rows, a, b)
            if n:
                out.append(f"| {a} | {b} | {n} | {wa} | {wb} | {sign_test_p(wa, wb):.3f} |")
    out += [
        "",
        "## Bumpiness and distance driven (Table 3 analogue, all trials)",
        "",
        "| planner | trials | bumpiness (m/s²)² ↓ | distance driven (m) ↑ | time on the straw ↑ | time (s) "
        "| plan latency median (ms) | delay applied (ms) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in planners:
        rs = [r for r in rows if r["planner"] == p]
        if not rs:
            continue

        def mean(key: str, rs: list[dict] = rs) -> float:
            v = [float(r[key]) for r in rs if r.get(key) is not None and math.isfinite(float(r[key]))]
            return float(np.mean(v)) if v else float("nan")

        def median(key: str, rs: list[dict] = rs) -> float:
            v = [float(r[key]) for r in rs if r.get(key) is not None and math.isfinite(float(r[key]))]
            return float(np.median(v)) if v else float("nan")

        def ci(key: str, rs: list[dict] = rs) -> str:
            v = np.array([float(r[key]) for r in rs if r.get(key) is not None and math.isfinite(float(r[key]))])
            if len(v) < 2:
                return ""
            half = 1.96 * float(v.std(ddof=1)) / math.sqrt(len(v))
            return f" ± {half:.{2 if key != 'bumpiness' else 3}f}"

        share = mean("straw_share")
        out.append(
            f"| {p} | {len(rs)} | {_fmt(mean('bumpiness'))}{ci('bumpiness')} | "
            f"{_fmt(mean('distance_driven'), 2)}{ci('distance_driven')} | "
            f"{'n/a' if not math.isfinite(share) else f'{100 * share:.0f} %'} | "
            f"{_fmt(mean('seconds'), 1)} | {_fmt(median('latency_median_ms'), 0)} | "
            f"{_fmt(median('latency_applied_ms'), 0)} |"
        )
    out += ["", "(± : 95 % interval of the mean, 1.96 standard errors over trials)"]
    outcomes = sorted({r["outcome"] for r in rows}, key=lambda o: (o != "arrived", o))
    out += [
        "",
        "## Termination reasons",
        "",
        "| planner | " + " | ".join(outcomes) + " |",
        "|---|" + "---|" * len(outcomes),
    ]
    for p in planners:
        rs = [r for r in rows if r["planner"] == p]
        if rs:
            c = collections.Counter(r["outcome"] for r in rs)
            out.append(f"| {p} | " + " | ".join(str(c.get(o, 0)) for o in outcomes) + " |")
    out += [
        "",
        "## Throughput",
        "",
        "| planner | trials | wall per trial (s, median) | trials per hour (one process) |",
        "|---|---|---|---|",
    ]
    for p in planners:
        w = [float(r["wall_seconds"]) for r in rows if r["planner"] == p]
        if w:
            out.append(f"| {p} | {len(w)} | {np.median(w):.0f} | {3600.0 / max(np.mean(w), 1e-9):.0f} |")
    out += [
        "",
        "## Trials",
        "",
        "| planner | goal (m) | world | outcome | time (s) | driven (m) | along course (m) | left (m) "
        "| bumpiness | on straw | plans | latency (ms) | wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(
        rows,
        key=lambda r: (
            list(planners).index(r["planner"]) if r["planner"] in planners else 99,
            r["distance"],
            r["world_seed"],
        ),
    ):
        share = r.get("straw_share", float("nan"))
        share = "n/a" if share is None or not math.isfinite(float(share)) else f"{100 * float(share):.0f} %"
        out.append(
            f"| {r['planner']} | {r['distance']:g} | {r['world_seed']} | {r['outcome']} | {r['seconds']:.1f} | "
            f"{r['distance_driven']:.2f} | {r['progress']:.1f} | {r['final_goal_distance']:.2f} | "
            f"{_fmt(r['bumpiness'])} | {share} | {r['plans']} | {_fmt(r['latency_median_ms'], 0)} | "
            f"{r['wall_seconds']:.0f} |"
        )
    return "\n".join(out) + "\n"


def build_parser() -> argparse.ArgumentParser:
    from cropnav.planner.cli_args import (
        ArgumentParser,
        nonnegative_float,
        nonnegative_int,
        positive_float,
        positive_int,
    )

    p = ArgumentParser(
        prog="cropnav eval nav",
        description="closed-loop point-goal trials in the simulator (the paper's Tables 2 and 3)",
    )
    p.add_argument(
        "--planner",
        nargs="+",
        default=list(PLANNERS),
        help="crop_lstm, badgr_modified (planner/weights/NAME.pt, or NAME=PATH), oracle, bicycle, or any model file",
    )
    p.add_argument(
        "--distance",
        type=positive_float,
        nargs="+",
        default=[15.0, 25.0, 45.0],
        help="goal distances along the course, m",
    )
    p.add_argument(
        "--trials",
        type=positive_int,
        nargs="+",
        default=[30, 30, 15],
        help="trials per distance (one number for all, or one per distance; default 30 30 15)",
    )
    p.add_argument(
        "--world-seed",
        type=nonnegative_int,
        default=1000,
        help="trial i runs in world SEED + i (default 1000: not a training world)",
    )
    p.add_argument("--appearance", default="default", choices=("default", "two_months_later"))
    p.add_argument(
        "--course",
        default="test",
        choices=("test", "train"),
        help="course family: test (the v2 benchmark's: sharp bends, edge trees, obstacles; default) "
        "or train (the collection family)",
    )
    p.add_argument(
        "--course-set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="change fields of the course family, e.g. curviness=0.5 (for choosing a family on tuning worlds; "
        "the report's header names them)",
    )
    p.add_argument(
        "--protocol",
        default="paper",
        choices=("paper", "legacy"),
        help="paper: leaving the straw blanket ends a trial (off_path; default); legacy: only stuck, "
        "collision, flipped and off_map do",
    )
    p.add_argument("--samples", type=positive_int, default=1024, help="K for the model planners (default 1024)")
    p.add_argument(
        "--oracle-samples",
        type=positive_int,
        default=256,
        help="K for the oracle (default 256: each is H x 0.3 s of physics; ~17 s a plan on 2 cores at H = 20)",
    )
    p.add_argument(
        "--horizon",
        type=positive_int,
        default=10,
        help="H for the model planners, steps of 0.3 s (default 10: the 3 s they were trained on; the "
        "models unroll any H, beyond 10 they extrapolate)",
    )
    p.add_argument(
        "--oracle-horizon",
        type=positive_int,
        default=20,
        help="H for the oracle, steps of 0.3 s (default 20: 6 s; with 10, the models' 3 s, it walked into "
        "traps that closed within its horizon: docs/NAVIGATION.md)",
    )
    p.add_argument("--sampler", default="mppi", choices=("mppi", "random"))
    p.add_argument("--sampler-seed", type=nonnegative_int, default=0)
    p.add_argument("--cost-weights", default="", metavar="goal=12,bumpy=1,ori=0.5,z=1")
    p.add_argument(
        "--latency",
        type=nonnegative_float,
        default=None,
        help="fixed delay for the model planners, s (default: each plan's measured wall time)",
    )
    p.add_argument(
        "--oracle-latency",
        type=nonnegative_float,
        default=0.1,
        help="delay applied to the oracle's plans, s (default 0.1)",
    )
    p.add_argument(
        "--timeout-speed", type=positive_float, default=0.5, help="time limit = distance / this + margin (m/s)"
    )
    p.add_argument("--timeout-margin", type=nonnegative_float, default=20.0, help="s")
    p.add_argument("--weights-dir", default=None, help="where shipped names resolve (default planner/weights)")
    p.add_argument("--threads", type=nonnegative_int, default=2, help="torch threads per process (default 2)")
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="processes, one world seed at a time each (with --ray local: the cluster's CPUs; default 1)",
    )
    from . import ray_tasks

    ray_tasks.add_arguments(p, memory_mb=TASK_MEMORY_MB)
    p.add_argument("--record-dir", default=None, help="record every trial (MCAP, plans included) under this folder")
    p.add_argument(
        "--out",
        default=None,
        help="markdown report; rows go to the same name .json, and to .rows.jsonl as each trial ends "
        "(default: a fresh runs/eval_nav/<UTC time>/nav.md)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep the trials already in --out's .rows.jsonl and run only the missing ones",
    )
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="JSON",
        help="run nothing: combine the rows of earlier runs' .json files (or the .rows.jsonl journal "
        "of a run not finished, default appearance) into one report",
    )
    return p


# What a trial's row depends on besides its planner, distance and world: a resumed run must not mix two of these.
_ROW_SETTINGS = (
    "course",
    "course_set",
    "protocol",
    "appearance",
    "samples",
    "sampler",
    "sampler_seed",
    "cost_weights",
    "weights",
    "horizon",
    "oracle_samples",
    "oracle_horizon",
    "latency",
    "oracle_latency",
    "timeout_speed",
    "timeout_margin",
)


def _row_settings(opts: dict) -> dict:
    return json.loads(json.dumps({k: opts[k] for k in _ROW_SETTINGS}, default=str))


def _settings_mismatch(path: Path, settings: dict) -> str | None:
    """Why the journal next to ``path`` was run with other settings than ``settings``; None when it was not
    (or when it predates the settings file, 2026-12-17: its rows are taken as they are)."""
    if not path.exists():
        return None
    try:
        before = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        return f"{path} is unreadable ({e}); pass another --out"
    changed = [k for k in _ROW_SETTINGS if before.get(k) != settings[k]]
    if not changed:
        return None
    k = changed[0]
    return (
        f"its trials were run with {k}={json.dumps(before.get(k))}, this command gives {json.dumps(settings[k])}"
        + (f" (and {len(changed) - 1} more setting(s))" if len(changed) > 1 else "")
        + "; give the run's settings or another --out"
    )


def main(argv: Sequence[str] | None = None) -> int:
    from cropnav.planner.cli_args import model_file_problem, usage_error
    from cropnav.planner.cost import CostWeights

    args = build_parser().parse_args(argv)
    try:
        CostWeights.parse(args.cost_weights)
    except (TypeError, ValueError) as exc:
        return usage_error("cropnav eval nav", f"--cost-weights {args.cost_weights!r}: {exc}")
    if args.merge:
        return _merge(args)
    from tqdm import tqdm

    if len(args.trials) == 1:
        trials = args.trials * len(args.distance)
    elif len(args.trials) == len(args.distance):
        trials = args.trials
    else:
        return usage_error(
            "cropnav eval nav",
            f"--trials takes one number or one per --distance ({len(args.distance)}), got {len(args.trials)}",
        )
    try:
        course_set = _course_overrides(args.course, args.course_set)
    except ValueError as exc:
        return usage_error("cropnav eval nav", f"--course-set: {exc}")
    weights: dict[str, str] = {}
    planners: list[str] = []
    for spec in args.planner:
        name, sep, path = spec.partition("=")
        if sep:
            weights[name] = path
        planners.append(name)
    from .navigation import weights_path

    for name in planners:
        if name in ("oracle", "bicycle"):
            continue
        path = weights_path(weights.get(name, name), args.weights_dir)
        if not path.exists():
            return usage_error(
                "cropnav eval nav", f"--planner: no model file for {name!r} ({path}); train it or pass {name}=PATH"
            )
        problem = model_file_problem(path)
        if problem:
            return usage_error("cropnav eval nav", f"--planner {name}: {problem}")
    if args.out is None:
        if args.resume:
            return usage_error("cropnav eval nav", "--resume needs the --out of the run to resume")
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%d-%H%M%S")
        args.out = str(Path("runs") / "eval_nav" / stamp / "nav.md")
    out_path = Path(args.out) if args.out else None
    opts = {
        "threads": args.threads,
        "sampler": args.sampler,
        "cost_weights": args.cost_weights,
        "sampler_seed": args.sampler_seed,
        "samples": args.samples,
        "oracle_samples": args.oracle_samples,
        "horizon": args.horizon,
        "oracle_horizon": args.oracle_horizon,
        "weights": weights,
        "weights_dir": args.weights_dir,
        "appearance": args.appearance,
        "timeout_speed": args.timeout_speed,
        "timeout_margin": args.timeout_margin,
        "latency": args.latency,
        "oracle_latency": args.oracle_latency,
        "record_dir": args.record_dir,
        "course": args.course,
        "course_set": course_set,
        "protocol": args.protocol,
    }
    done: list[dict] = []
    journal = out_path.with_suffix(".rows.jsonl") if out_path else None
    if journal is not None:
        journal.parent.mkdir(parents=True, exist_ok=True)
        settings_file = out_path.with_suffix(".settings.json")
        settings = _row_settings(opts)
        if args.resume and journal.exists():
            problem = _settings_mismatch(settings_file, settings)
            if problem:
                return usage_error("cropnav eval nav", f"--resume {out_path}: {problem}")
            for line in journal.read_text().splitlines():
                try:
                    done.append(json.loads(line))
                except json.JSONDecodeError:
                    continue  # a line cut short by a kill
        elif journal.exists():
            journal.unlink()
        settings_file.write_text(json.dumps(settings, indent=1))
    finished = {(r["planner"], float(r["distance"]), int(r["world_seed"])) for r in done}
    per_seed: dict[int, list] = collections.defaultdict(list)
    for d, n in zip(args.distance, trials):
        for i in range(n):
            for name in planners:
                if (name, float(d), args.world_seed + i) not in finished:
                    per_seed[args.world_seed + i].append((name, float(d), i))
    if args.jobs <= 1 and not args.ray:  # one process: one world at a time keeps its simulator
        tasks = [(seed, jobs, opts) for seed, jobs in sorted(per_seed.items())]
    else:  # a pool or Ray: one trial per task, so the journal gains every trial as it ends (nothing lost to a stop)
        tasks = [(seed, [job], opts) for seed, jobs in sorted(per_seed.items()) for job in jobs]
    total = sum(len(j) for _, j, _ in tasks)
    rows: list[dict] = [r for r in done if r["planner"] in planners]
    if rows:
        print(f"cropnav eval nav: resuming {out_path}: {len(rows)} trials done, {total} to run", file=sys.stderr)
    wall0 = time.perf_counter()
    bar = tqdm(total=total, unit="trial", disable=args.no_progress, file=sys.stderr)

    def show(r: TrialResult) -> None:
        bar.update(1)
        bar.set_postfix_str(f"{r.planner} {r.distance:g} m seed {r.world_seed}: {r.outcome}")
        if journal is not None:  # nothing lost when a long run is stopped: --resume takes it from here
            with journal.open("a") as f:
                f.write(json.dumps(r.to_dict(), default=str) + "\n")

    failed: list = []
    try:
        if args.ray:

            def add(part: list[dict]) -> None:
                rows.extend(part)
                for r in part:
                    show(TrialResult(**r))

            opts_abs = _ray_opts(opts)
            failed = _run_on_ray(args, [(seed, jobs, opts_abs) for seed, jobs, _ in tasks], bar, add)
        elif args.jobs <= 1:
            for task in tasks:
                rows += run_seed(task, progress=show)
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(args.jobs) as pool:
                for part in pool.imap_unordered(run_seed, tasks):
                    rows += part
                    for r in part:
                        show(TrialResult(**r))
    finally:
        bar.close()
        _close_cache()
    wall = time.perf_counter() - wall0
    import torch

    head = "\n".join(
        [
            "# Closed-loop point-goal navigation (`cropnav eval nav`)",
            "",
            f"- command: `cropnav eval nav {' '.join(argv if argv is not None else sys.argv[1:])}`",
            f"- date: {datetime.datetime.now(datetime.UTC).strftime('%Y-%m-%d %H:%M UTC')}; "
            f"wall {wall:.0f} s on {os.cpu_count()} CPU(s) ({platform.processor() or platform.machine()}), "
            f"torch {torch.__version__}, {args.threads} thread(s) x "
            + (f"{args.jobs} job(s)" if not args.ray else f"Ray tasks (--ray {args.ray})"),
            f"- worlds {args.world_seed}..{args.world_seed + max(trials) - 1} (trial i in world {args.world_seed} + i), "
            f"course family {args.course}"
            + (f" with {', '.join(f'{k}={v}' for k, v in course_set.items())}" if course_set else "")
            + f", appearance {args.appearance}, protocol {args.protocol} "
            f"({'off the straw ends a trial' if args.protocol == 'paper' else 'no off_path termination'}); "
            f"goal = course.point_along(distance), given in the start robot frame",
            f"- K = {args.samples} (oracle {args.oracle_samples}), H = {args.horizon} x 0.3 s (oracle {args.oracle_horizon}), "
            f"sampler {args.sampler}, "
            f"cost weights {args.cost_weights or 'default (goal 12, bumpy 1, ori 0.5, z 1)'}",
            f"- delay: {'measured plan wall time' if args.latency is None else f'{args.latency:g} s'} "
            f"(oracle {args.oracle_latency:g} s); time limit distance / {args.timeout_speed:g} m/s + "
            f"{args.timeout_margin:g} s; success = true position within 1 m of the goal",
            "",
        ]
    )
    report = summarize(rows, planners, args.distance, header=head)
    print(report)
    if out_path is not None:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        out_path.write_text(report)
        out_path.with_suffix(".json").write_text(json.dumps({"rows": rows, "args": vars(args)}, indent=1, default=str))
        print(f"wrote {out_path} and {out_path.with_suffix('.json')}", file=sys.stderr)
    if failed:
        for f in failed:
            print(f"cropnav eval nav: {f.key} failed {f.attempts} time(s): {f.error}", file=sys.stderr)
        print(
            f"cropnav eval nav: error: {len(failed)} trial(s) failed twice; --resume runs them again",
            file=sys.stderr,
        )
        return 1
    return 0


def _merge(args: argparse.Namespace) -> int:
    rows: list[dict] = []
    heads = []
    for path in args.merge:
        if str(path).endswith(".rows.jsonl"):  # a run still going (or stopped): its journal, args from the command
            text = Path(path).read_text().splitlines()
            d = {"rows": [json.loads(line) for line in text if line.strip().endswith("}")], "args": {}}
        else:
            d = json.loads(Path(path).read_text())
        appearance = d.get("args", {}).get("appearance", "default")
        for r in d["rows"]:  # the same planner under another appearance is another row of the tables
            if appearance != "default" and "," not in r["planner"]:
                r = dict(r, planner=f"{r['planner']}, {appearance.replace('_', ' ')}")
            rows.append(r)
        heads.append(
            f"- {path}: "
            + ", ".join(
                f"{k}={v}"
                for k, v in d.get("args", {}).items()
                if k
                in (
                    "planner",
                    "distance",
                    "trials",
                    "world_seed",
                    "samples",
                    "oracle_samples",
                    "horizon",
                    "oracle_horizon",
                    "course_set",
                    "threads",
                    "jobs",
                    "appearance",
                    "course",
                    "protocol",
                )
            )
        )
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    order = [p for p in PLANNERS if p in planners] + [p for p in planners if p not in PLANNERS]
    distances = sorted({float(r["distance"]) for r in rows})
    head = "\n".join(["# Closed-loop point-goal navigation (`cropnav eval nav`, merged runs)", "", *heads, ""])
    report = summarize(rows, order, distances, header=head)
    print(report)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(report)
        out.with_suffix(".json").write_text(json.dumps({"rows": rows, "merged": args.merge}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    from cropnav.planner.cli_args import run_main

    raise SystemExit(run_main(main, prog="cropnav eval nav"))
