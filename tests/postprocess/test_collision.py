"""Collision constraint (postprocess.collision): hand-computed stop points, what it must leave alone, sampler wiring."""
from __future__ import annotations

import math

import pytest
import torch

from nuplan_pidimt.config import CollisionGuidanceConfig, FeatureConfig
from nuplan_pidimt.diffusion.sde import VPSDE
from nuplan_pidimt.diffusion.solver import DPMSolverPP
from nuplan_pidimt.postprocess.collision import CollisionGuidance, box_circles, delay_profile, retime
from nuplan_pidimt.postprocess.pipeline import PostProcessing
from nuplan_pidimt.schema import AgentChannel, StaticChannel

from tests.helpers.ego import EGO_L, EGO_W, OFFSET, lone_ego, put_cone

FEAT = FeatureConfig(future_steps=80, num_neighbors=6, num_predicted_neighbors=2, num_static_objects=2)
T = FEAT.future_steps
TIMES = torch.arange(0, T + 1, dtype=torch.float32) * FEAT.future_dt_s  # [1 + T] incl. the current frame


def scene():
    """Ego alone at the origin heading +x; no neighbours, no static objects."""
    a, v = FEAT.num_agents, FEAT.past_frames
    past = torch.zeros(1, a, v, 11)
    mask = torch.zeros(1, a, v, dtype=torch.bool)
    past[0, 0, :, AgentChannel.COS] = 1.0
    past[0, 0, :, AgentChannel.WIDTH], past[0, 0, :, AgentChannel.LENGTH] = EGO_W, EGO_L
    mask[0, 0] = True
    s = FEAT.num_static_objects
    batch = dict(agents_past=past, agents_past_mask=mask, static_objects=torch.zeros(1, s, 10),
                 static_objects_mask=torch.zeros(1, s, dtype=torch.bool))
    neighbours = torch.zeros(1, FEAT.num_predicted_neighbors, T + 1, 4)
    neighbours[..., 2] = 1.0
    return batch, neighbours, torch.zeros(1, FEAT.num_predicted_neighbors, dtype=torch.bool)


def set_agent(batch, i: int, x: float, y: float, vx: float = 0.0, vy: float = 0.0, width: float = 2.0,
              length: float = 5.0, heading: float = 0.0) -> None:
    row = batch["agents_past"][0, i, -1]
    row[AgentChannel.X], row[AgentChannel.Y] = x, y
    row[AgentChannel.COS], row[AgentChannel.SIN] = math.cos(heading), math.sin(heading)
    row[AgentChannel.VX], row[AgentChannel.VY] = vx, vy
    row[AgentChannel.WIDTH], row[AgentChannel.LENGTH] = width, length
    batch["agents_past_mask"][0, i, -1] = True


def straight_plan(speed_mps: float) -> torch.Tensor:
    plan = torch.zeros(1, T + 1, 4)
    plan[0, :, 0] = speed_mps * TIMES
    plan[0, :, 2] = 1.0
    return plan


def guidance(**kw) -> CollisionGuidance:
    """The constraint alone, with the hand-computed answers' settings unless given: 0.5 m margin, no acceleration
    cap, the decoded neighbours as predicted only."""
    base = dict(margin_m=0.5, max_accel_mps2=None, constant_velocity_decoded=False)
    base.update(kw)
    return CollisionGuidance(CollisionGuidanceConfig(enabled=True, **base), FEAT)


def test_stops_behind_a_stationary_lead_at_the_hand_computed_point() -> None:
    batch, nb, valid = scene()
    set_agent(batch, 1, x=20.0, y=0.0)  # decoded neighbour 1: stopped car, centre 20 m ahead
    nb[0, 0, :, 0] = 20.0
    valid[0, 0] = True
    out, delay = guidance(margin_m=0.5).apply(straight_plan(10.0), batch, nb, valid)
    # ego front circle: centre = rear axle + 1.461 + (5.176 / 2 - 2.297 / 2), radius 2.297 / 2;
    # lead rear circle: centre 20 - (2.5 - 1.0), radius 1.0; gap = radii + margin
    stop_x = 20.0 - 1.5 - (EGO_W / 2 + 1.0 + 0.5) - (OFFSET + EGO_L / 2 - EGO_W / 2)
    assert stop_x == pytest.approx(12.951, abs=1e-3)
    x = out[0, :, 0]
    assert float(x.max()) == pytest.approx(stop_x, abs=1e-4)
    assert torch.all(x[1:] >= x[:-1] - 1e-6)  # never backwards
    assert torch.all(x <= straight_plan(10.0)[0, :, 0] + 1e-5)  # never ahead of the network's timing
    assert float(x[1]) < 1.0  # starts braking now (the network's plan had 1.0 m at 0.1 s)
    assert torch.allclose(out[0, :, 1], torch.zeros(T + 1)) and torch.allclose(out[0, :, 2], torch.ones(T + 1))
    assert delay.shape == (1, T) and float(delay[0, -1]) == pytest.approx(80.0 - stop_x, abs=1e-3)


def test_headway_adds_the_current_speed_times_headway_to_the_clearance() -> None:
    batch, nb, valid = scene()
    batch["agents_past"][0, 0, -1, AgentChannel.VX] = 10.0  # ego at 10 m/s now
    set_agent(batch, 1, x=40.0, y=0.0)
    nb[0, 0, :, 0] = 40.0
    valid[0, 0] = True
    out, _ = guidance(margin_m=0.5, headway_s=1.0).apply(straight_plan(10.0), batch, nb, valid)
    stop_x = 40.0 - 1.5 - (EGO_W / 2 + 1.0 + 0.5 + 10.0) - (OFFSET + EGO_L / 2 - EGO_W / 2)  # 10 m more gap
    assert float(out[0, :, 0].max()) == pytest.approx(stop_x, abs=1e-4)


@pytest.mark.parametrize("where", ["adjacent_lane", "next_lane_close", "behind", "overlapping_now"])
def test_leaves_the_plan_alone_when_delaying_cannot_or_need_not_help(where: str) -> None:
    batch, nb, valid = scene()
    x, y = {"adjacent_lane": (20.0, 3.7), "next_lane_close": (20.0, 2.2), "behind": (-10.0, 0.0),
            "overlapping_now": (3.0, 0.0)}[where]
    set_agent(batch, 1, x=x, y=y)
    nb[0, 0, :, 0], nb[0, 0, :, 1] = x, y
    valid[0, 0] = True
    plan = straight_plan(10.0)
    out, delay = guidance().apply(plan, batch, nb, valid)
    assert torch.equal(out, plan) and float(delay.abs().max()) == 0.0


def test_crossing_vehicle_yielded_to_only_when_the_plan_runs_into_it() -> None:
    # a non-decoded neighbour (constant velocity) crossing the ego's path at x = 40 m, heading +y at 10 m/s
    def crossing_at(t_cross_s: float):
        batch, nb, valid = scene()
        set_agent(batch, 5, x=40.0, y=-10.0 * t_cross_s, vy=10.0, heading=math.pi / 2)
        return batch, nb, valid

    g = guidance(margin_m=0.5, horizon_s=8.0)
    plan = straight_plan(10.0)  # the ego is at x = 40 - 4 (front at 40) around t = 3.6 s
    # it crosses at 1 s, long before the ego gets there: nothing to do
    out, _ = g.apply(plan, *crossing_at(1.0))
    assert torch.equal(out, plan)
    # it crosses at 3.6 s, right when the ego would: the ego waits behind it
    out, delay = g.apply(plan, *crossing_at(3.6))
    assert float(delay.max()) > 1.0
    batch, _, _ = crossing_at(3.6)
    ego_c, ego_r, _ = g.ego_circles(out[:, 1:], batch)  # [1, T, C, 2]
    cur = batch["agents_past"][0, 5, -1]
    t = TIMES[1:]
    agent_xy = torch.stack([torch.full_like(t, 40.0), cur[AgentChannel.Y] + 10.0 * t], dim=-1)  # [T, 2]
    agent_c, agent_r = box_circles(agent_xy, torch.tensor([0.0, 1.0]).expand(T, 2), torch.full((T,), 2.0),
                                   torch.full((T,), 5.0), 3)
    gap = (ego_c[0, :, :, None] - agent_c[:, None]).norm(dim=-1).amin(dim=(1, 2))  # [T]
    assert float(gap.min()) >= float(ego_r[0] + agent_r[0]) - 1e-4  # the circles never overlap


def test_static_objects_and_the_switches() -> None:
    batch, nb, valid = scene()
    st = batch["static_objects"][0, 0]
    st[StaticChannel.X], st[StaticChannel.COS] = 15.0, 1.0
    st[StaticChannel.WIDTH], st[StaticChannel.LENGTH] = 0.5, 0.5  # a cone: one circle of radius 0.25 m
    batch["static_objects_mask"][0, 0] = True
    plan = straight_plan(5.0)
    out, _ = guidance(margin_m=0.0).apply(plan, batch, nb, valid)
    front = OFFSET + EGO_L / 2 - EGO_W / 2 + EGO_W / 2  # rear axle -> front circle's leading point [m]
    assert float(out[0, :, 0].max()) == pytest.approx(15.0 - 0.25 - front, abs=1e-4)
    off, _ = guidance(static_objects=False).apply(plan, batch, nb, valid)
    assert torch.equal(off, plan)


def test_delay_profile_and_retime_by_hand() -> None:
    times = torch.tensor([1.0, 2.0, 4.0])
    d = delay_profile(torch.tensor([[0.0, 4.0, 0.0]]), times)  # 4 m of delay needed at 2 s
    assert torch.allclose(d, torch.tensor([[1.0, 4.0, 4.0]]))  # (1/2)^2 * 4 before, carried after
    d3 = delay_profile(torch.tensor([[0.0, 8.0, 0.0]]), times, exponent=3.0)  # constant jerk: (1/2)^3 * 8 = 1
    assert torch.allclose(d3, torch.tensor([[1.0, 8.0, 8.0]]))
    s = retime(torch.tensor([[1.0, 2.0, 3.0]]), torch.tensor([[0.0, 1.5, 0.5]]))
    assert torch.allclose(s, torch.tensor([[0.5, 0.5, 2.5]]))  # min over later targets: 1, 0.5, 2.5
    assert torch.allclose(retime(torch.tensor([[1.0, 2.0]]), torch.tensor([[3.0, 3.0]])), torch.zeros(1, 2))


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="margin_m"):
        CollisionGuidanceConfig(margin_m=-1.0)
    with pytest.raises(ValueError, match="iterations"):
        CollisionGuidanceConfig(iterations=0)
    with pytest.raises(ValueError, match="delay_exponent"):
        CollisionGuidanceConfig(delay_exponent=0.5)
    with pytest.raises(ValueError, match="CollisionGuidanceConfig"):
        CollisionGuidance({"enabled": True}, FEAT)  # type: ignore[arg-type]


def test_solver_data_fn_sees_every_prediction() -> None:
    sde = VPSDE()
    seen = []

    def data_fn(x0, t):
        seen.append(float(t[0]))
        return x0

    x = torch.randn(2, 3, generator=torch.Generator().manual_seed(0))
    solver = DPMSolverPP(sde)
    plain = solver.sample(lambda x_, t_: 0.5 * x_, x, steps=5)
    hooked = solver.sample(lambda x_, t_: 0.5 * x_, x, steps=5, data_fn=data_fn)
    assert torch.equal(plain, hooked) and len(seen) == 6  # 5 steps + denoise to zero
    zeroed = solver.sample(lambda x_, t_: 0.5 * x_, x, steps=5, data_fn=lambda x0, t: torch.zeros_like(x0))
    assert torch.equal(zeroed, torch.zeros_like(x))  # denoise-to-zero returns the (constrained) prediction


def test_sample_plans_applies_it_in_the_solver_and_after_phnn() -> None:
    from tests.helpers.sampling import FEAT as TINY, StandIn, make_batch, tiny_cfg

    from nuplan_pidimt.inference import sample_plans

    cfg = tiny_cfg(phnn=True)
    t_frames = TINY.future_steps
    k = torch.arange(0, t_frames + 1, dtype=torch.float32)
    plan = torch.zeros(3, TINY.num_decoded_agents, 1 + t_frames, 4)
    plan[:, 0, :, 0] = 1.0 * k  # the ego's x0 oracle: 10 m/s straight ahead
    plan[..., 2] = 1.0
    plan[:, 1:, :, 0] = 100.0  # neighbours far ahead
    model = StandIn(cfg, lambda x, t: model.normalizer.normalize_state(plan))
    batch = lone_ego(make_batch())
    g = CollisionGuidance(CollisionGuidanceConfig(enabled=True, margin_m=0.0, max_accel_mps2=None), TINY)
    off = sample_plans(model, batch, steps=3)
    on = sample_plans(model, batch, steps=3, post=PostProcessing(collision=g))
    assert torch.equal(on.ego, off.ego)  # nothing in the way: bit-identical
    assert on.collision_delay is not None and float(on.collision_delay.abs().max()) == 0.0
    # a cone 9 m ahead: every sample stops before it, also after the PHNN re-timed the first frames
    put_cone(batch, 9.0)
    on = sample_plans(model, batch, steps=3, post=PostProcessing(collision=g))
    front = OFFSET + EGO_L / 2
    assert float(on.ego[..., 0].max()) <= 9.0 - 0.25 - front + 1e-4
    assert float(off.ego[..., 0].max()) > 9.0
    only_solver = CollisionGuidance(CollisionGuidanceConfig(enabled=True, margin_m=0.0, max_accel_mps2=None,
                                                            after_phnn=False), TINY)
    assert sample_plans(model, batch, steps=3, post=PostProcessing(collision=only_solver)).collision_delay is None


def test_constant_velocity_copy_of_the_decoded_neighbours() -> None:
    batch, nb, valid = scene()
    set_agent(batch, 1, x=20.0, y=0.0)  # stopped now ...
    nb[0, 0, :, 0] = 20.0 + 30.0 * TIMES  # ... but predicted to drive off at 30 m/s
    valid[0, 0] = True
    plan = straight_plan(10.0)
    assert torch.equal(guidance().apply(plan, batch, nb, valid)[0], plan)  # the prediction alone: nothing ahead
    out, _ = guidance(constant_velocity_decoded=True).apply(plan, batch, nb, valid)
    assert float(out[0, :, 0].max()) == pytest.approx(12.951, abs=1e-3)  # its current velocity: stop behind it


def test_a_constrained_plan_that_hardly_moves_becomes_an_exact_standstill() -> None:
    batch, nb, valid = scene()
    set_agent(batch, 1, x=7.35, y=0.0)  # its rear circle allows the ego 0.30 m before the 0.5 m clearance
    nb[0, 0, :, 0] = 7.35
    valid[0, 0] = True
    plan = straight_plan(2.0)
    plan[0, 1:, 1] = 0.05 * torch.sin(3.0 * TIMES[1:])  # stop-and-go plan with lateral position noise
    out, _ = guidance(standstill_m=0.5).apply(plan, batch, nb, valid)
    assert torch.equal(out[0, 1:], plan[0, :1].expand(T, 4))  # every frame = the current pose
    moved, _ = guidance(standstill_m=0.0).apply(plan, batch, nb, valid)
    assert 0.2 < float(moved[0, -1, 0]) < 0.4  # without it: creeps the 0.3 m
    # in a batch, only the constrained sample is snapped: a slow plan with nothing in the way is left as it is
    slow = straight_plan(0.05)
    two = {k: torch.cat([v, v]) for k, v in batch.items()}
    two["agents_past_mask"][1, 1:] = False  # sample 1: no neighbour
    out2, _ = guidance(standstill_m=0.5).apply(torch.cat([plan, slow]), two, torch.cat([nb, nb]),
                                                torch.cat([valid, torch.zeros_like(valid)]))
    assert torch.equal(out2[0, 1:], plan[0, :1].expand(T, 4)) and torch.equal(out2[1], slow[0])


def test_acceleration_cap_from_the_current_speed() -> None:
    batch, nb, valid = scene()
    batch["agents_past"][0, 0, -1, AgentChannel.VX] = 2.0  # 2 m/s now
    plan = torch.zeros(1, T + 1, 4)
    plan[0, :, 0] = 2.0 * TIMES + 1.5 * TIMES ** 2  # the network: 3 m/s^2 from 2 m/s
    plan[0, :, 2] = 1.0
    out, delay = guidance(max_accel_mps2=2.0).apply(plan, batch, nb, valid)
    assert torch.allclose(out[0, :, 0], 2.0 * TIMES + 1.0 * TIMES ** 2, atol=1e-4)  # 2 m/s^2 exactly
    assert float(delay[0, -1]) == pytest.approx(0.5 * 8.0 ** 2, abs=1e-3)
    gentle = straight_plan(2.0)  # already below the cap: untouched
    assert torch.equal(guidance(max_accel_mps2=2.0).apply(gentle, batch, nb, valid)[0], gentle)


def test_near_path_prefilter_changes_nothing(monkeypatch) -> None:
    """The cheap pre-filter only skips obstacles that cannot block the path: same plans as checking them all."""
    import nuplan_pidimt.postprocess.collision as collision

    gen = torch.Generator().manual_seed(0)
    g = guidance(margin_m=1.0, horizon_s=8.0)
    for _ in range(20):
        batch, nb, valid = scene()
        for i in range(1, FEAT.num_agents):  # decoded and constant-velocity agents scattered ahead, some moving
            x, y = float(torch.rand(1, generator=gen)) * 80.0, float(torch.randn(1, generator=gen)) * 4.0
            vx, vy = float(torch.randn(1, generator=gen)) * 3.0, float(torch.randn(1, generator=gen))
            set_agent(batch, i, x=x, y=y, vx=vx, vy=vy)
            if i <= FEAT.num_predicted_neighbors:
                nb[0, i - 1, :, 0], nb[0, i - 1, :, 1] = x + vx * TIMES, y + vy * TIMES
                valid[0, i - 1] = True
        plan = straight_plan(float(torch.rand(1, generator=gen)) * 12.0)
        fast, _ = g.apply(plan, batch, nb, valid)
        with monkeypatch.context() as m:
            m.setattr(collision, "_near_path", lambda ego_c, ego_r, obs_c, *a, **k: torch.ones(
                obs_c.shape[2], dtype=torch.bool))
            full, _ = g.apply(plan, batch, nb, valid)
        assert torch.equal(fast, full)


def test_skip_behind_rear_yields_to_a_vehicle_alongside_that_cuts_in() -> None:
    batch, nb, valid = scene()
    set_agent(batch, 1, x=0.0, y=3.5, vx=12.0)  # alongside, its centre behind the ego's centre (1.461 m)
    k = torch.clamp(TIMES / 2.0, max=1.0)
    nb[0, 0, :, 0] = 12.0 * TIMES.clamp(max=2.0)  # predicted: cuts in over 2 s, then stops 24 m ahead
    nb[0, 0, :, 1] = 3.5 * (1.0 - k)
    valid[0, 0] = True
    plan = straight_plan(10.0)
    centre, _ = guidance(skip_behind="centre").apply(plan, batch, nb, valid)
    assert torch.equal(centre, plan)  # left alone: its centre is behind ours now
    rear, _ = guidance(skip_behind="rear").apply(plan, batch, nb, valid)
    assert float(rear[0, -1, 0]) < 24.0 - 2.5 - 4.049  # yielded: stops behind where it stops
    with pytest.raises(ValueError, match="skip_behind"):
        CollisionGuidanceConfig(skip_behind="front")


def test_variant_changes_only_the_named_fields() -> None:
    g = guidance(margin_m=1.0)
    assert g.variant(margin_m=1.0) is g and g.variant() is g
    v = g.variant(headway_s=1.5, skip_behind="rear")
    assert (v.cfg.headway_s, v.cfg.skip_behind, v.cfg.margin_m) == (1.5, "rear", 1.0) and g.cfg.headway_s == 0.0
    with pytest.raises(ValueError, match="skip_behind"):
        g.variant(skip_behind="side")


# --- crowds: only the obstacles the plan runs into are paired with every path pose ------------------------------
CROWD = FeatureConfig(future_steps=80, num_neighbors=300, num_predicted_neighbors=10, num_static_objects=5)


def crowd_scene(seed: int):
    """300 valid agents scattered around the ego (random_batch: N(0, 20 m) positions, random headings, speeds),
    moving predicted neighbours, a curving ego plan at 4-12 m/s."""
    from nuplan_pidimt.schema import random_batch

    g = torch.Generator().manual_seed(seed)
    batch = random_batch(CROWD, 1, generator=g, with_targets=False, fill=1.0)
    past = batch["agents_past"]
    past[0, 0, -1, AgentChannel.X:AgentChannel.SIN + 1] = torch.tensor([0.0, 0.0, 1.0, 0.0])
    past[0, 0, -1, AgentChannel.WIDTH], past[0, 0, -1, AgentChannel.LENGTH] = EGO_W, EGO_L
    past[0, 0, -1, AgentChannel.VX] = 4.0 + 8.0 * float(torch.rand(1, generator=g))
    n = CROWD.num_predicted_neighbors
    cur = past[0, 1:1 + n, -1]
    nb = torch.zeros(1, n, T + 1, 4)
    nb[0, :, :, 0] = cur[:, 0, None] + cur[:, AgentChannel.VX, None] * TIMES
    nb[0, :, :, 1] = cur[:, 1, None] + cur[:, AgentChannel.VY, None] * TIMES + 0.1 * TIMES ** 2
    nb[0, :, :, 2], nb[0, :, :, 3] = cur[:, AgentChannel.COS, None], cur[:, AgentChannel.SIN, None]
    valid = torch.ones(1, n, dtype=torch.bool)
    speed, yaw_rate = float(past[0, 0, -1, AgentChannel.VX]), 0.1 * float(torch.randn(1, generator=g))
    heading = yaw_rate * TIMES
    plan = torch.zeros(1, T + 1, 4)
    step = speed * FEAT.future_dt_s
    plan[0, 1:, 0] = torch.cumsum(step * torch.cos(heading[:-1]), 0)
    plan[0, 1:, 1] = torch.cumsum(step * torch.sin(heading[:-1]), 0)
    plan[0, :, 2], plan[0, :, 3] = torch.cos(heading), torch.sin(heading)
    return plan, batch, nb, valid


def reference_obstacles(g: CollisionGuidance, batch, neighbours, neighbours_valid):
    """CollisionGuidance.obstacles before the crowd work: box_circles on every time of every box, then transposed."""
    from nuplan_pidimt.geometry.path import unit_vector

    cfg, f, tc = g.cfg, g.features, g.num_frames
    past, past_mask = batch["agents_past"], batch["agents_past_mask"]
    centres, heads, widths, lengths, valids, nows = [], [], [], [], [], []
    n_pred = neighbours.shape[1]
    fut = neighbours[:, :, 1:tc + 1]
    centres.append(fut[..., 0:2])
    heads.append(unit_vector(fut[..., 2:4]))
    nows.append(neighbours[:, :, 0, 0:2])
    cur = past[:, 1:1 + n_pred, -1]
    widths.append(cur[..., AgentChannel.WIDTH])
    lengths.append(cur[..., AgentChannel.LENGTH])
    valids.append(neighbours_valid[:, :, None].expand(-1, -1, tc))
    first_cv = 1 if cfg.constant_velocity_decoded else 1 + n_pred
    cur = past[:, first_cv:, -1]
    t = torch.arange(1, tc + 1, dtype=past.dtype) * f.future_dt_s
    centres.append(cur[..., None, 0:2] + t[None, None, :, None] * cur[..., None, AgentChannel.VX:AgentChannel.VY + 1])
    nows.append(cur[..., 0:2])
    heads.append(unit_vector(cur[..., None, AgentChannel.COS:AgentChannel.SIN + 1]).expand(-1, -1, tc, -1))
    widths.append(cur[..., AgentChannel.WIDTH])
    lengths.append(cur[..., AgentChannel.LENGTH])
    valids.append(past_mask[:, first_cv:, -1, None].expand(-1, -1, tc))
    st, st_mask = batch["static_objects"], batch["static_objects_mask"]
    centres.append(st[..., None, 0:2].expand(-1, -1, tc, -1))
    nows.append(st[..., 0:2])
    heads.append(unit_vector(st[..., None, StaticChannel.COS:StaticChannel.SIN + 1]).expand(-1, -1, tc, -1))
    widths.append(st[..., StaticChannel.WIDTH])
    lengths.append(st[..., StaticChannel.LENGTH])
    valids.append(st_mask[:, :, None].expand(-1, -1, tc))
    centre, head = torch.cat(centres, dim=1), torch.cat(heads, dim=1)
    width, length, valid = torch.cat(widths, dim=1), torch.cat(lengths, dim=1), torch.cat(valids, dim=1)
    circles, radius = box_circles(centre, head, width[:, :, None].expand_as(centre[..., 0]),
                                  length[:, :, None].expand_as(centre[..., 0]), cfg.circles_per_box)
    valid = valid & torch.isfinite(circles).all(-1).all(-1) & (width > 0)[:, :, None] & (length > 0)[:, :, None]
    return circles.transpose(1, 2), radius[:, :, 0], valid.transpose(1, 2), torch.cat(nows, dim=1)


@pytest.mark.parametrize("seed", range(6))
def test_crowd_plans_are_those_of_pairing_every_obstacle(seed: int, monkeypatch) -> None:
    """A crowd of 300 agents: the pre-filtered constraint gives the plans of the unfiltered one (every obstacle
    paired with every path pose, obstacles built box by box and time by time)."""
    import nuplan_pidimt.postprocess.collision as collision

    plan, batch, nb, valid = crowd_scene(seed)
    g = CollisionGuidance(CollisionGuidanceConfig(enabled=True), CROWD)
    fast, fast_delay = g.apply(plan, batch, nb, valid)
    fast_again, _ = g.apply(plan, batch, nb, valid)  # the scene's obstacles come from the cache now
    assert torch.equal(fast, fast_again)
    with monkeypatch.context() as m:
        m.setattr(g, "obstacles", lambda *a: reference_obstacles(g, *a))
        m.setattr(collision, "_near_path", lambda ego_c, ego_r, obs_c, *a, **k: torch.ones(
            obs_c.shape[2], dtype=torch.bool))
        m.setattr(collision, "_runs_into", lambda ego_c, ego_r, ego_h, arc, obs_c, *a: torch.ones(
            obs_c.shape[0], obs_c.shape[2], dtype=torch.bool))
        full, full_delay = g.apply(plan, batch, nb, valid)
    torch.testing.assert_close(fast, full, rtol=0.0, atol=1e-5)
    torch.testing.assert_close(fast_delay, full_delay, rtol=0.0, atol=1e-5)
    assert float(fast_delay.max()) > 0.1  # the crowd does get in the way


def test_crowd_pairs_only_the_obstacles_the_plan_runs_into(monkeypatch) -> None:
    """The pose x time pairing (path_bounds) sees the few obstacles the plan runs into, not the crowd: its cost
    no longer grows with the number of agents in range."""
    import nuplan_pidimt.postprocess.collision as collision

    seen, run_into = [], []
    real = collision.path_bounds

    def recording(*args):  # type: ignore[no-untyped-def]
        bound, conflict = real(*args)
        seen.append(args[4].shape[2])
        run_into.append(int(conflict.any(0).sum()))
        return bound, conflict

    monkeypatch.setattr(collision, "path_bounds", recording)
    for seed in range(6):
        plan, batch, nb, valid = crowd_scene(seed)
        CollisionGuidance(CollisionGuidanceConfig(enabled=True), CROWD).apply(plan, batch, nb, valid)
    assert seen and seen == run_into, (seen, run_into)  # every obstacle paired is one the plan runs into
    assert max(seen) < 30  # of 315 obstacles (300 agents + 10 predicted copies + 5 static)
