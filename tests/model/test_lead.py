"""The lead conditioning: hand-made scenes with hand-computed gaps, and the zero start of its embedding."""
import dataclasses

import pytest
import torch

from nuplan_pidimt.model.testing import tiny_config
from nuplan_pidimt.model.lead import GAP_SCALE_M, MAX_GAP_M, SPEED_SCALE_MPS, LeadEmbedding, lead_state
from nuplan_pidimt.schema import AgentChannel as A, StaticChannel as S


def _scene(k=3, s=2, v=4):
    agents = torch.zeros(1, 1 + k, v, 11)
    mask = torch.zeros(1, 1 + k, v, dtype=torch.bool)
    static = torch.zeros(1, s, 10)
    static_mask = torch.zeros(1, s, dtype=torch.bool)
    return {"agents_past": agents, "agents_past_mask": mask, "static_objects": static,
            "static_objects_mask": static_mask}


def _agent(b, i, x, y, vx=0.0, vy=0.0, length=4.0, width=2.0, heading_cos=1.0, heading_sin=0.0):
    row = b["agents_past"][0, i, -1]
    row[A.X], row[A.Y], row[A.COS], row[A.SIN], row[A.VX], row[A.VY] = x, y, heading_cos, heading_sin, vx, vy
    row[A.LENGTH], row[A.WIDTH] = length, width
    b["agents_past_mask"][0, i, -1] = True


def test_lead_gaps_hand_computed():
    b = _scene()
    _agent(b, 0, 0.0, 0.0, vx=5.0)  # ego: rear axle at the origin, 2 m wide, 5 m/s
    _agent(b, 1, 20.0, 0.5, vx=3.0)  # car ahead in the lane: |dy| 0.5 < 1 + 1 + 0.3, gap 20 - 2 = 18 m
    _agent(b, 2, 10.0, 5.0, vy=-2.0, length=0.5, width=0.5)  # pedestrian crossing: y = 5, 3, 1 at 0, 1, 2 s
    _agent(b, 3, 30.0, -3.0)  # a car in the next lane: |dy| 3 > 2.3, never a lead
    b["static_objects"][0, 0, [S.X, S.Y, S.COS, S.WIDTH, S.LENGTH]] = torch.tensor([-5.0, 0.0, 1.0, 0.5, 0.5])
    b["static_objects_mask"][0, 0] = True  # a cone behind the ego: not ahead
    out = lead_state(b)[0]
    assert out.shape == (10,)
    # now and in 1 s: the car, 18 m and 18 + 3 = 21 m ahead, at 3 m/s
    torch.testing.assert_close(out[0:3], torch.tensor([1.0, 18.0 / GAP_SCALE_M, 3.0 / SPEED_SCALE_MPS]))
    torch.testing.assert_close(out[3:6], torch.tensor([1.0, 21.0 / GAP_SCALE_M, 3.0 / SPEED_SCALE_MPS]))
    # in 2 s: the pedestrian at y = 1 (|1| < 1 + 0.25 + 0.3), gap 10 - 0.25, speed along x 0
    torch.testing.assert_close(out[6:9], torch.tensor([1.0, 9.75 / GAP_SCALE_M, 0.0]))
    assert out[9] == pytest.approx(5.0 / SPEED_SCALE_MPS)


def test_static_blocks_and_turned_box():
    b = _scene()
    _agent(b, 0, 0.0, 1.0, vx=0.0)  # ego offset 1 m to the left of the line
    # a car across the lane (heading 90 deg): half extents 1 along x, 2 across; at y = -2.2 it reaches -0.2
    _agent(b, 1, 12.0, -2.2, heading_cos=0.0, heading_sin=1.0)  # |dy| = 3.2 < 1 + 2 + 0.3: lead, gap 11
    b["static_objects"][0, 1, [S.X, S.Y, S.COS, S.WIDTH, S.LENGTH]] = torch.tensor([8.0, 1.0, 1.0, 0.4, 0.4])
    b["static_objects_mask"][0, 1] = True  # a cone 8 m ahead in the ego's lane: gap 7.8, the nearer lead
    out = lead_state(b)[0]
    torch.testing.assert_close(out[0:3], torch.tensor([1.0, 7.8 / GAP_SCALE_M, 0.0]))


def test_no_lead_and_padding_ignored():
    b = _scene()
    _agent(b, 0, 0.0, 0.0, vx=2.0)
    b["agents_past"][0, 1, -1, A.X] = 10.0  # a padded slot with a position: not valid, not a lead
    out = lead_state(b)[0]
    for h in range(3):
        torch.testing.assert_close(out[3 * h:3 * h + 3], torch.tensor([0.0, MAX_GAP_M / GAP_SCALE_M, 0.0]))


def test_far_object_is_no_lead():
    b = _scene()
    _agent(b, 0, 0.0, 0.0)
    _agent(b, 1, MAX_GAP_M + 5.0, 0.0)
    assert lead_state(b)[0, 0] == 0.0


def test_embedding_starts_at_zero_and_model_keeps_its_outputs():
    from nuplan_pidimt.model.pidimt import PiDiMT
    from nuplan_pidimt.schema import random_batch

    emb = LeadEmbedding(16, 32)
    b = _scene()
    _agent(b, 0, 0.0, 0.0, vx=5.0)
    _agent(b, 1, 20.0, 0.0)
    assert torch.equal(emb(b), torch.zeros(1, 16))
    base = tiny_config("small")
    torch.manual_seed(0)
    plain = PiDiMT(base).eval()
    lead = PiDiMT(dataclasses.replace(base, lead_conditioning=True)).eval()
    missing = lead.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith(PiDiMT.ZERO_START_PREFIXES) for k in missing)
    batch = random_batch(base.features, batch_size=2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.equal(plain.encode(batch).route, lead.encode(batch).route)
