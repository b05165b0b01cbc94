"""The planner's inference path: the same rollouts as ``rollout``, rearranged for speed.

``rollout`` in crop.py and badgr.py is the readable version of Algorithm 1
(training uses it, and the tests use it as the oracle). The planner calls
``plan_rollout``, which for one encoded image and no gradients comes here:
K = 1024 sequences whose time goes into a few small products repeated H
times. The functions here compute the same numbers (float32, equal to
``rollout`` within rounding: tests/test_fast_rollout.py checks 1e-4 on random
models, crop settings the shipped models do not use, and the shipped
weights) from the same modules' weights, read afresh on every call (nothing
is cached, so training or loading weights never leaves a stale copy), by:

- **splitting the LSTM input** f(s_t, a_{t+h}, c_{t+h}) into its parts: the
  state part W_s s_t is one vector per plan and joins the biases; the
  action embedding of all H steps is one product before the loop.
- **feature-major layout**: every per-sample tensor is (features, K), and one
  buffer holds [h_pos | action | crop | 1 | h_bump], so each cell's gates
  (bias included, by the row of ones) are one product of a contiguous block
  of rows, each gate is a contiguous block of the result, and the new h is
  written straight back into the buffer: no concatenation, no copies, dense
  element-wise steps.
- **one sigmoid for all four gates**: tanh(x) = 1 - 2 sigmoid(-2x), with the
  -2 folded into the g-gate rows; each step is one sigmoid over the gates,
  three ``addcmul`` and one more sigmoid for tanh(c) (torch's CPU tanh is
  about 3x slower than its sigmoid here, and ``LSTMCell``'s in-place tanh on
  a gate slice slower still).
- **the crop as a product instead of roi_align**: roi_align of a box of fixed
  size is, along each axis, a sum of tent-shaped bilinear weights over the
  feature map's rows (columns), and crop_fc's linear layer folds into the
  reduced feature map once per plan: a table T (E, S S hf wf). A step's crop
  embedding is relu(T M + b), M the outer product of the row and the column
  weights (112 x K for the 4 x 7 map).
- **the first step once**: all K sequences start from the same hidden state
  and crop the same point, so that part of step 1 is one column.
- **the heads folded with the label normalisation** (dP, dR and bumpiness are
  affine in the last layer), the two position heads stacked into one
  product, and the bumpiness head, which feeds nothing back, applied to all
  H steps at once at the end (BADGR: every head at the end).
- **threads over samples, not over operations** (:func:`split_rollout`).

Anything else (one encoding per sequence, as in training; gradients) falls
back to ``rollout``.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, cast

import torch
from torch import nn

from ..geometry import integrate_deltas_torch, integrate_step_torch
from ..planning import torch_threads
from .common import Prediction

__all__ = [
    "LSTMCells",
    "FeatureCrop",
    "lstm_weights",
    "crop_table",
    "crop_axis_offsets",
    "crop_axis_weights",
    "crop_lstm_rollout",
    "badgr_rollout",
    "fast_rollout_supported",
    "split_rollout",
]


# --- LSTM cells -----------------------------------------------------------------


def _gate_scale(hidden: int, like: torch.Tensor) -> torch.Tensor:
    """(4 hidden, 1) row scale: 1 for the sigmoid gates i, f, o; -2 for g (tanh(x) = 1 - 2 sigmoid(-2x))."""
    s = like.new_ones(4 * hidden, 1)
    s[2 * hidden : 3 * hidden] = -2.0
    return s


def lstm_weights(cell: nn.LSTMCell | nn.LSTM) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(w_ih (4h, in), w_hh (4h, h), b_ih + b_hh (4h,)) of an LSTMCell or a one-layer LSTM."""
    if isinstance(cell, nn.LSTM):
        if cell.num_layers != 1 or cell.bidirectional or cell.proj_size or not cell.bias:
            raise ValueError("fast rollout expects a one-layer, one-way LSTM with biases")
        # nn.LSTM's per-layer parameters are looked up by name: typed Tensor | Module
        w_ih, w_hh, b_ih, b_hh = (
            cast(torch.Tensor, getattr(cell, f"{k}_l0")) for k in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")
        )
        return w_ih, w_hh, b_ih + b_hh
    if not cell.bias:
        raise ValueError("fast rollout expects LSTM cells with biases")
    assert cell.bias_ih is not None and cell.bias_hh is not None
    return cell.weight_ih, cell.weight_hh, cell.bias_ih + cell.bias_hh


class LSTMCells:
    """One or two LSTM cells of one width that read the same input, stepped together over H steps.

    ``x[h]`` (rows, K) holds step h's [h_0 | input | 1 | h_1] (h_1 only with
    two cells), so that each cell's [h | input | 1] or [input | 1 | h] is one
    contiguous block of rows: one product per cell gives its gates with the
    bias, no copies. The caller writes step h's ``inputs(h)`` (``n_in``
    rows); :meth:`step` writes the new hidden states into ``x[h + 1]``, so
    every step's output stays where the heads read it (:meth:`outputs`). Gates
    in torch's order (i, f, g, o), all through one sigmoid (the g rows are
    scaled by -2: tanh(x) = 1 - 2 sigmoid(-2x)).
    """

    def __init__(self, cells: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]], n: int, steps: int):
        # each: (w_in (4h, n_in), w_hh (4h, h), bias (4h,)) in torch's layout
        if len(cells) not in (1, 2):
            raise ValueError("one or two cells")
        w_in, w_hh, _ = cells[0]
        self.hidden = h = w_hh.shape[1]
        self.n_in = k = w_in.shape[1]
        self.m = len(cells)
        scale = _gate_scale(h, w_in)
        ws = []
        for idx, (wi, wh, b) in enumerate(cells):
            blocks = [wh, wi, b[:, None]] if idx == 0 else [wi, b[:, None], wh]
            ws.append(torch.cat(blocks, dim=1) * scale)
        self.weights = ws  # (4h, h + k + 1) each
        self.rows = rows = h + k + 1 + (h if self.m == 2 else 0)
        self.x = w_in.new_empty(steps + 1, rows, n)
        self.x[:, h + k] = 1.0
        self.gates = w_in.new_empty(self.m, 4 * h, n)

    def inputs(self, step: int) -> torch.Tensor:
        """(n_in, K): step ``step``'s input rows."""
        return self.x[step, self.hidden : self.hidden + self.n_in]

    def outputs(self, cell: int) -> torch.Tensor:
        """(H, hidden, K): the cell's output after each step."""
        lo = 0 if cell == 0 else self.hidden + self.n_in + 1
        return self.x[1:, lo : lo + self.hidden]

    def _blocks(self, step: int) -> list[torch.Tensor]:
        x, h, k = self.x[step], self.hidden, self.n_in
        return [x[0 : h + k + 1]] + ([x[h:]] if self.m == 2 else [])

    def _h_out(self, step: int) -> torch.Tensor:
        x, h, k = self.x[step + 1], self.hidden, self.n_in
        return x.as_strided((self.m, h, x.shape[1]), ((h + k + 1) * x.shape[1], x.shape[1], 1), x.storage_offset())

    def _update(self, step: int, c: torch.Tensor) -> torch.Tensor:
        """Sigmoid'ed gates and c (m, h, n or 1) -> new c; the new h is written into ``x[step + 1]``."""
        s, n = self.gates, self.hidden
        i, f, g, o = s[:, :n], s[:, n : 2 * n], s[:, 2 * n : 3 * n], s[:, 3 * n :]
        c_new = torch.addcmul(torch.addcmul(i, i, g, value=-2.0), f, c)  # f c + i tanh(g)
        t = torch.mul(c_new, -2.0).sigmoid_()
        torch.addcmul(o, o, t, value=-2.0, out=self._h_out(step))  # o tanh(c)
        return c_new

    def step(self, step: int, c: torch.Tensor) -> torch.Tensor:
        for w, xb, g in zip(self.weights, self._blocks(step), self.gates):
            torch.mm(w, xb, out=g)
        self.gates.sigmoid_()
        return self._update(step, c)

    def first_step(self, n_own: int, shared: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor) -> torch.Tensor:
        """Step 0 when every column has the same h0, c0 (m, h) and the same input rows after the
        first ``n_own`` (``shared``, (n_in - n_own,)): that part of the gates is computed once.
        ``inputs(0)[:n_own]`` is read."""
        h = self.hidden
        one = shared.new_ones(1)
        own_rows = self.inputs(0)[:n_own]
        for idx, (w, g) in enumerate(zip(self.weights, self.gates)):
            own = slice(h, h + n_own) if idx == 0 else slice(0, n_own)
            rest = [h0[idx], shared, one] if idx == 0 else [shared, one, h0[idx]]
            w_rest = torch.cat([w[:, :h], w[:, h + n_own :]], dim=1) if idx == 0 else w[:, n_own:]
            row = w_rest @ torch.cat(rest)
            torch.addmm(row[:, None], w[:, own], own_rows, out=g)
        self.gates.sigmoid_()
        return self._update(0, c0[:, :, None])


# --- heads ------------------------------------------------------------------------


def _pose_heads(model):
    """(W1 (2 hh, h), b1 (2 hh, 1), W2 (6, 2 hh), b2 (6, 1)): head_dp and head_dr stacked, feature-major,
    the output in SI (dP, dR: the label normalisation folded into the last layer)."""
    dp, dr = model.head_dp, model.head_dr
    if not (len(dp) == len(dr) == 3):
        raise ValueError("fast rollout expects two-layer heads")
    w1 = torch.cat([dp[0].weight, dr[0].weight])
    b1 = torch.cat([dp[0].bias, dr[0].bias])[:, None]
    hh = dp[0].out_features
    w2 = dp[2].weight.new_zeros(6, 2 * hh)
    w2[:3, :hh] = dp[2].weight * model.dp_std[:, None]
    w2[3:, hh:] = dr[2].weight * model.dr_std[:, None]
    b2 = torch.cat([dp[2].bias * model.dp_std + model.dp_mean, dr[2].bias * model.dr_std + model.dr_mean])[:, None]
    return w1, b1, w2, b2


def _bump_head(model, h_all: torch.Tensor) -> torch.Tensor:
    """(H, hidden, N) bumpiness LSTM outputs -> (N, H) bumpiness in SI."""
    hb = model.head_bump
    z = torch.baddbmm(hb[0].bias[:, None], hb[0].weight.expand(h_all.shape[0], -1, -1), h_all).clamp_min_(0.0)
    w = hb[2].weight * model.bump_std[0]
    b = hb[2].bias[:, None] * model.bump_std[0] + model.bump_mean[0]
    return torch.baddbmm(b, w.expand(h_all.shape[0], -1, -1), z)[:, 0].t()  # (H, 1, N) -> (N, H)


def _action_embedding(model, actions: torch.Tensor) -> torch.Tensor:
    """a_{t+h} embedded for all steps, feature-major (H, E, N), in one product."""
    lin = model.action_fc[0]
    a = model.norm_actions(actions).permute(1, 2, 0)  # (H, 2, N)
    return torch.matmul(lin.weight, a).add_(lin.bias[:, None]).clamp_min_(0.0)


# --- crop ---------------------------------------------------------------------------


def crop_axis_offsets(config) -> torch.Tensor:
    """roi_align's sample points of a crop_cells-wide box, relative to its centre cell: (S, sr)."""
    s = config.crop_samples
    sr = config.sampling_ratio if config.sampling_ratio > 0 else max(1, math.ceil(config.crop_cells / s))
    b = config.crop_cells / s
    pb = torch.arange(s, dtype=torch.float32)[:, None]
    i = torch.arange(sr, dtype=torch.float32)[None, :]
    return -config.crop_cells / 2 + pb * b + (i + 0.5) * (b / sr)


def crop_axis_weights(
    centres: torch.Tensor, offsets: torch.Tensor, index: torch.Tensor, sizes: torch.Tensor, *, check: bool = True
) -> torch.Tensor:
    """roi_align's bilinear weights along an axis, summed per bin: (R, N) centres -> (S, R, N).

    Row r of ``centres`` is the crop centre (in cells, centres at integers)
    along an axis of ``sizes[r]`` cells, and the result's row r is the weight
    of that axis' cell ``index[r]`` (rows of several axes can be stacked). A sample at y weighs cell i by
    max(0, 1 - |y - i|) after y is clamped into [0, size - 1]; with ``check``,
    a sample beyond [-1, size] weighs nothing (roi_align's rules, separable
    between the axes). The sum over a bin's samples is not yet divided by
    their number.
    """
    s, sr = offsets.shape
    sizes, index = sizes.to(centres.dtype)[:, None], index.to(centres.dtype)[:, None]
    y = offsets.reshape(-1, 1, 1) + centres  # (S sr, R, N)
    w = torch.clamp(y, min=torch.zeros_like(sizes), max=sizes - 1.0).sub_(index).abs_().neg_().add_(1.0).clamp_min_(0.0)
    if check:
        w.mul_(((y >= -1.0) & (y <= sizes)).to(w.dtype))
    return w.reshape(s, sr, *w.shape[1:]).sum(1)


def crop_table(model, fmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """crop_fc's linear layer folded into one (C, hf, wf) feature map: T (E, S S hf wf) and its bias (E, 1),
    columns in (bin_y, bin_x, row, col) order."""
    s = model.config.crop_samples
    lin = model.crop_fc[0]
    ch, hf, wf = fmap.shape
    w = lin.weight.reshape(-1, ch, s, s)  # (E, C, S_y, S_x): roi_align's (C, S, S) flattened
    table = torch.einsum("ecyx,crw->eyxrw", w, fmap).reshape(-1, s * s * hf * wf)
    return table.contiguous(), lin.bias[:, None]


class FeatureCrop:
    """Crop-LSTM's Crop(P) on one reduced feature map: pose -> crop centre -> relu(T M + b), feature-major."""

    def __init__(self, model, fmap: torch.Tensor):
        c = model.config
        self.model = model
        w, h = c.image_width, c.image_height
        _, hf, wf = fmap.shape
        self.hf, self.wf = hf, wf
        self.table, self.bias = crop_table(model, fmap)
        offsets = crop_axis_offsets(c).to(fmap)
        self.offsets = offsets
        self.table /= offsets.shape[1] ** 2  # the mean over a bin's sr x sr samples
        # pixels -> cells: c = (u + 0.5) Wf / W - 0.5 (planner.geometry.pixels_to_feature_cells)
        f = fmap.new_tensor
        self.scale, self.shift = f([wf / w, hf / h]), f([0.5 * wf / w - 0.5, 0.5 * hf / h - 0.5])
        half = c.crop_cells / 2
        self.inside = c.crop_inside
        # a box inside the map keeps every sample within [-1, size]: no sample to drop
        self.check = not (c.crop_inside and half <= min(hf, wf) / 2)
        self.lo = f([min(half - 0.5, (wf - 1) / 2), min(half - 0.5, (hf - 1) / 2)])
        self.hi = f([max(wf - 0.5 - half, (wf - 1) / 2), max(hf - 0.5 - half, (hf - 1) / 2)])
        # the centres' rows for crop_axis_weights: v for the hf rows, then u for the wf rows
        self.rows = torch.tensor([1] * hf + [0] * wf, device=fmap.device)
        self.index = f(list(range(hf)) + list(range(wf)))
        self.sizes = f([hf] * hf + [wf] * wf)

    def __call__(self, P: torch.Tensor, R: torch.Tensor, out: torch.Tensor):
        """Crop embeddings of poses P (N, 3), R (N, 3, 3) into ``out`` (E, N); returns the crop centres (N, 2)."""
        m = self.model
        uv = m.clamp_to_image(m.crop_point_pixels(P, R))
        cell = torch.addcmul(self.shift, uv, self.scale)  # (N, 2) u, v in cells
        if self.inside:  # the crop box inside the feature map
            cell = torch.clamp(cell, min=self.lo, max=self.hi)
            uv = (cell + 0.5) / self.scale - 0.5
        n = P.shape[0]
        w = crop_axis_weights(
            cell.t().index_select(0, self.rows), self.offsets, self.index, self.sizes, check=self.check
        )
        wy, wx = w[:, : self.hf], w[:, self.hf :]  # (S, hf, N), (S, wf, N)
        mix = (wy[:, None, :, None, :] * wx[None, :, None, :, :]).reshape(-1, n)  # (S S hf wf, N)
        torch.addmm(self.bias, self.table, mix, out=out).clamp_min_(0.0)
        return uv


# --- rollouts -------------------------------------------------------------------------


def fast_rollout_supported(encoding: dict, actions: torch.Tensor) -> bool:
    """The fast path covers one encoded image broadcast to every sequence, without gradients."""
    grad = torch.is_grad_enabled() and (actions.requires_grad or any(v.requires_grad for v in encoding.values()))
    return (
        not grad
        and all(v.shape[0] == 1 for v in encoding.values())
        and actions.dim() == 3
        and actions.shape[0] >= 1
        and actions.shape[1] >= 1
    )


_POOLS: dict[int, ThreadPoolExecutor] = {}  # by worker count, made on first use, kept
_POOLS_LOCK = threading.Lock()
MIN_PART = 128  # sequences per thread, at least


def _in_one_thread(fn, *args):
    torch.set_num_threads(1)  # this worker's own OpenMP setting (and MKL's)
    return fn(*args)


def split_rollout(fn, model, encoding: dict, actions: torch.Tensor, threads: int | None = None) -> Prediction:
    """``fn(model, encoding, actions)`` with the K sequences split between threads, each
    running single-threaded ops, and the parts joined.

    The sequences are independent, so this is the same prediction. It replaces
    torch's per-operation OpenMP parallelism, which pays a synchronisation
    after each of the rollout's ~1000 small operations: when other processes
    keep the cores busy, OpenMP's spin-waiting thread takes the time its
    partner needs, and a 2-thread plan took seconds instead of tens of
    milliseconds here (the workers' single thread never waits for another).
    ``threads``: the caller's torch thread count by default.
    """
    threads = torch.get_num_threads() if threads is None else int(threads)
    parts = max(1, min(threads, actions.shape[0] // MIN_PART))
    with torch_threads(1):
        if parts == 1:
            return fn(model, encoding, actions)
        with _POOLS_LOCK:
            pool = _POOLS.get(parts - 1)
            if pool is None:
                pool = _POOLS[parts - 1] = ThreadPoolExecutor(max_workers=parts - 1, thread_name_prefix="rollout")
        chunks = actions.chunk(parts)
        futures = [pool.submit(_in_one_thread, fn, model, encoding, a) for a in chunks[1:]]
        first = fn(model, encoding, chunks[0])
        preds = [first] + [f.result() for f in futures]
    joined: dict[str, Any] = {
        f.name: (None if getattr(first, f.name) is None else torch.cat([getattr(p, f.name) for p in preds]))
        for f in dataclasses.fields(Prediction)
    }
    return Prediction(**joined)


def _stack_poses(dps: list, drs: list, Ps: list, Rs: list):
    dp = torch.stack(dps).permute(2, 0, 1)  # (H, 3, N) -> (N, H, 3)
    dr = torch.stack(drs).permute(2, 0, 1)
    return dp, dr, torch.stack(Ps, dim=1), torch.stack(Rs, dim=1)


@torch.no_grad()
def crop_lstm_rollout(model, encoding: dict, actions: torch.Tensor) -> Prediction:
    """:meth:`CropLSTM.rollout` (Algorithm 1) for a batch-1 encoding, rearranged (module docstring)."""
    c = model.config
    n, H = actions.shape[:2]
    ea, ec = c.action_embed, c.crop_embed
    crop = FeatureCrop(model, encoding["fmap"][0])
    # LSTM input x = [a (ea), crop (ec), s (es)]: the state part joins the bias.
    s = encoding["state_embed"][0]
    parts = []
    for cell in (model.cell_pos, model.cell_bump):
        w_ih, w_hh, b = lstm_weights(cell)
        parts.append((w_ih[:, : ea + ec], w_hh, b + w_ih[:, ea + ec :] @ s))
    cells = LSTMCells(parts, n, H)
    cells.x[:H, c.hidden : c.hidden + ea] = _action_embedding(model, actions)  # a_{t+h}, all steps
    w1, b1, w2, b2 = _pose_heads(model)
    h0 = torch.stack([encoding["h_pos"][0], encoding["h_bump"][0]])
    c0 = torch.stack([encoding["c_pos"][0], encoding["c_bump"][0]])
    h_pos = cells.outputs(0)
    P = actions.new_zeros(n, 3)
    R = torch.eye(3, dtype=actions.dtype, device=actions.device).expand(n, 3, 3)
    dps: list[torch.Tensor] = []
    drs: list[torch.Tensor] = []
    Ps: list[torch.Tensor] = []
    Rs: list[torch.Tensor] = []
    uvs: list[torch.Tensor] = []
    c_state: torch.Tensor
    for h in range(H):
        if h == 0:
            # All n sequences start at the robot's own pose: one crop, one hidden state.
            c1 = actions.new_empty(ec, 1)
            uv = crop(P[:1], R[:1], out=c1).expand(n, 2)
            c_state = cells.first_step(ea, c1[:, 0], h0, c0)
        else:
            uv = crop(P, R, out=cells.inputs(h)[ea:])  # c_{t+h} = Crop(P_{t+h-1})
            c_state = cells.step(h, c_state)
        out = torch.addmm(b2, w2, torch.addmm(b1, w1, h_pos[h]).clamp_min_(0.0))  # (6, n): dP, dR in SI
        dP, dR = out[:3], out[3:]
        P, R = integrate_step_torch(P, R, dP.t(), dR.t())  # P_{t+h} = P_{t+h-1} + R_{t+h-1} dP; R_{t+h} = R_{t+h-1} dR
        for lst, v in zip((dps, drs, Ps, Rs, uvs), (dP, dR, P, R, uv)):
            lst.append(v)
    dp, dr, positions, rotations = _stack_poses(dps, drs, Ps, Rs)
    return Prediction(
        dp=dp,
        dr=dr,
        bump=_bump_head(model, cells.outputs(1)),
        positions=positions,
        rotations=rotations,
        crop_uv=torch.stack(uvs, dim=1),
    )


@torch.no_grad()
def badgr_rollout(model, encoding: dict, actions: torch.Tensor) -> Prediction:
    """:meth:`_Badgr.rollout` for a batch-1 encoding: the LSTM(s) stepped by hand, the heads on all steps at once."""
    c = model.config
    n, H = actions.shape[:2]
    hid, ea = c.hidden, c.action_embed
    names = ("pos", "bump") if model.two_lstms else ("pos",)
    cells = LSTMCells([lstm_weights(getattr(model, f"lstm_{k}")) for k in names], n, H)
    cells.x[:H, hid : hid + ea] = _action_embedding(model, actions)
    h0 = torch.stack([encoding[f"h_{k}"][0] for k in names])
    c0 = torch.stack([encoding[f"c_{k}"][0] for k in names])
    c_state = cells.first_step(ea, h0.new_empty(0), h0, c0)
    for h in range(1, H):
        c_state = cells.step(h, c_state)
    w1, b1, w2, b2 = _pose_heads(model)
    hp = cells.outputs(0)  # (H, hid, n)
    z = torch.baddbmm(b1, w1.expand(H, -1, -1), hp).clamp_min_(0.0)
    out = torch.baddbmm(b2, w2.expand(H, -1, -1), z).permute(2, 0, 1)  # (n, H, 6)
    dp, dr = out[..., :3], out[..., 3:]
    positions, rotations = integrate_deltas_torch(dp, dr)
    return Prediction(
        dp=dp, dr=dr, bump=_bump_head(model, cells.outputs(len(names) - 1)), positions=positions, rotations=rotations
    )
