"""bench.py's stage profile on a reduced tiny config: every stage present, the rows sum to the step in ms and
in FLOPs, the FLOPs are the step's, and the hooks change nothing the step computes."""
import math

import pytest
import torch

from bench import Device, count_flops, downstream_case, pretrain_case, profiled_step, stage_profile
from crisp import CRISPConfig
from e2e import DownstreamConfig

CFG = dict(dim=32, ffn_dim=64, heads=4, bev_h=16, bev_w=16, img_h=32, img_w=64, n_future=1, n_future_eval=1,
           w_tau=[1.0, 1.0])
BACKBONE = ["image encoder", "radar encoder", "TSA", "SCA", "RCA", "MIG (rendering)", "FFN"]
ROWS = {"pretrain": ["data", *BACKBONE, "decoder", "targets (thin_points)", "L_occ (sparse ray)", "L_dense (vidar)",
                     "optimizer (clip + AdamW)", "other", "step"],
        "downstream": ["data", *BACKBONE, "detect head", "track / agent query (bev_at)", "map head", "motion head",
                       "occupancy head", "plan head", "targets", "L_det", "L_map", "L_motion", "L_occ", "L_plan",
                       "optimizer (clip + AdamW)", "other", "step"]}


def make(name):
    cfg = CRISPConfig.preset("tiny", **CFG)
    return pretrain_case(cfg, 2) if name == "pretrain" else downstream_case(cfg, DownstreamConfig(map_hw=(16, 16)), 2)


@pytest.mark.parametrize("name", ["pretrain", "downstream"])
def test_rows_sum_to_the_step(name, one_thread):
    case = make(name)
    res = stage_profile(Device("cpu"), case, steps=1, rate=1e10)
    rows = res["rows"]
    assert list(rows) == ROWS[name]
    parts = [r for k, r in rows.items() if k != "step"]
    assert all(r["ms"] >= 0 and (r["fwd_ms"] or 0) >= 0 and (r["bwd_ms"] or 0) >= 0 and r["flops"] >= 0
               for r in rows.values())
    assert math.isclose(sum(r["ms"] for r in parts), res["step_ms"], rel_tol=1e-9)
    assert math.isclose(rows["step"]["fwd_ms"] + rows["step"]["bwd_ms"] + rows["data"]["ms"]
                        + rows["optimizer (clip + AdamW)"]["ms"], res["step_ms"], rel_tol=1e-9)
    assert sum(r["flops"] for r in parts) == res["flops"]
    assert res["flops"] == count_flops(case.step)[1]
    # the forward and the backward of the layers with weights are found: FLOPs in both directions
    for stage in ("image encoder", "TSA", "SCA", "FFN"):
        assert rows[stage]["fwd_flops"] > 0 and rows[stage]["bwd_flops"] > 0, stage
    assert rows["image encoder"]["calls"] == 2                   # the history frame and the current one
    assert rows["data"]["flops"] == 0 and rows["data"]["fwd_ms"] is None


@pytest.mark.parametrize("name", ["pretrain", "downstream"])
def test_hooks_change_nothing(name, one_thread):
    a, b = make(name), make(name)
    torch.manual_seed(1)
    loss_a = a.step()
    torch.manual_seed(1)
    loss_b, rows = profiled_step(b, Device("cpu").clock)
    assert rows["TSA"]["calls"] > 0
    assert torch.equal(loss_a, loss_b)
    for (k, p), q in zip(a.model.named_parameters(), b.model.parameters()):
        assert torch.equal(p, q), k
