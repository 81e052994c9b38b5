"""build_inputs on real scenes: frames, masks and shapes."""

from __future__ import annotations

import pytest
import torch
from model_fixtures import shared_dir

from grbo.model.inputs import build_inputs


def _scene():
    data = shared_dir() / "data" / "womd"
    if not data.is_dir():
        pytest.skip("../shared/data/womd not present")
    from grbo.data.womd import read_scenarios

    return next(iter(read_scenarios(sorted(data.glob("wod_637f*.tfrecord")))))


def test_build_inputs_recentres_on_the_sdc_and_keeps_sim_agents():
    from grbo.tokens.vocab import MotionVocab

    scn = _scene()
    inp = build_inputs(scn, MotionVocab.default())
    b, a = scn.agents.mask.shape
    assert inp.token.shape == (b, a, 18) and inp.pose.shape == (b, a, 18, 3)
    sdc = int(scn.sdc_index[0])
    # the SDC's logged pose at step 10 is the working-frame origin
    assert torch.allclose(inp.origin[0, :2], scn.agents.xy[0, sdc, 10])
    assert inp.pose[0, sdc, 1, :2].norm() < 0.1  # its tokenized pose sits at the origin (quantisation)
    assert torch.equal(inp.sim_mask, scn.agents.sim_mask)
    assert not inp.valid[~inp.sim_mask].any()  # as CAT-K, only agents valid at step 10 exist
    assert inp.valid[inp.sim_mask][:, 1].all()
    # back to the scene frame within float32 rounding of WOMD coordinates
    back = inp.to_scene(inp.gt_pose)
    v = inp.gt_valid & scn.agents.valid[:, :, 5::5]  # logged (not extrapolated) steps
    assert (back[..., :2][v] - scn.agents.xy[:, :, 5::5][v]).abs().max() < 2e-3
    assert inp.map_valid.sum() > 500 and inp.map_xy[inp.map_valid].abs().max() < 1000
