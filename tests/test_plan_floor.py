"""``cropnav bench plan --floor``: the plan's product arithmetic, counted, and the machine's product rate."""

import pytest
import torch

from cropnav.planner.bench_plan import default_camera, main, plan_flops, sgemm_rate
from cropnav.planner.models import build_model


def test_the_counted_arithmetic_of_a_badgr_rollout_is_its_lstm_cells_and_heads():
    torch.manual_seed(0)
    m = build_model("badgr_modified", camera=default_camera())
    c = m.config
    k, H = 64, 10
    h, ea, hh = c.hidden, c.action_embed, c.head_hidden
    _, roll = plan_flops(m, k=k, horizon=H)
    # two cells, each (4h, h + ea + 1) x (h + ea + 1, K) on steps 2..H; step 1 multiplies only the
    # action rows per sample; heads: the stacked pose heads (2 hh, h), (6, 2 hh), the bump head (hh, h), (1, hh)
    cells = 2 * 2 * 4 * h * (h + ea + 1) * k * (H - 1) + 2 * 2 * 4 * h * ea * k
    heads = 2 * k * H * (2 * hh * h + 6 * 2 * hh + hh * h + hh)
    action = 2 * k * H * ea * 2
    assert roll == pytest.approx(cells + heads + action, rel=0.01)
    # the rollout's arithmetic grows with K; the encoder's does not
    enc2, roll2 = plan_flops(m, k=2 * k, horizon=H)
    assert roll2 == pytest.approx(2 * roll, rel=0.01)
    assert enc2 == plan_flops(m, k=k, horizon=H)[0] > 0


def test_the_product_rate_is_measured_per_thread():
    rate = sgemm_rate(threads=1, rows=64, inner=64, cols=64, seconds=0.05)
    assert 1e8 < rate < 1e13


def test_floor_prints_a_row_per_model_and_k(capsys):
    assert main(["--models", "badgr_modified", "--ks", "64", "--repeats", "1", "--threads", "1", "--floor"]) == 0
    out = capsys.readouterr().out
    assert "arithmetic floor" in out
    row = [ln for ln in out.splitlines() if ln.startswith("badgr_modified") and "%" in ln]
    assert len(row) == 1
