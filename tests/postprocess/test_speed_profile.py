"""Jerk-penalised re-timing of the ego plan (nuplan_pidimt.postprocess.speed_profile): hand-computed answers."""
from __future__ import annotations

import pytest
import torch

from nuplan_pidimt.config import FeatureConfig, SpeedSmoothingConfig
from nuplan_pidimt.postprocess.pipeline import PostProcessing
from nuplan_pidimt.postprocess.speed_profile import SpeedSmoother, jerk_response, smooth_arclength
from nuplan_pidimt.schema import EgoChannel

FEAT = FeatureConfig(future_steps=80)
DT = FEAT.future_dt_s
T = FEAT.future_steps
TIMES = torch.arange(1, T + 1, dtype=torch.float64) * DT  # [T]


def weights(onset: float = 10.0, later: float = 3.0) -> torch.Tensor:
    return torch.where(torch.arange(T, dtype=torch.float64) * DT < 1.0 - 1e-9, torch.tensor(onset),
                       torch.tensor(later))


def braking(v0: float, decel: float) -> torch.Tensor:
    """[1, T] arc length of a constant deceleration from v0 to a stop (exact per frame)."""
    t_stop = v0 / decel
    t = TIMES.clamp_max(t_stop)
    return (v0 * t - 0.5 * decel * t * t)[None]


def derivatives(s: torch.Tensor):
    """Finite-difference speed, acceleration and jerk of [1, T] arc lengths (frame 0 at s = 0)."""
    sp = torch.cat([torch.zeros(1, 1, dtype=s.dtype), s], dim=1)
    v = (sp[:, 1:] - sp[:, :-1]) / DT
    a = (v[:, 1:] - v[:, :-1]) / DT
    return v, a, (a[:, 1:] - a[:, :-1]) / DT


def test_jerk_response_by_hand() -> None:
    m = jerk_response(4, 0.1)
    dt3 = 0.1 ** 3
    # a unit jerk on [0, dt): s(dt) = dt^3 / 6; then s(2 dt) = ((2 dt)^3 - dt^3) / 6 = 7 dt^3 / 6; none before
    assert m[0, 0].item() == pytest.approx(dt3 / 6)
    assert m[1, 0].item() == pytest.approx(7 * dt3 / 6)
    assert m[2, 0].item() == pytest.approx((27 - 8) * dt3 / 6)
    assert m[0, 1].item() == 0.0 and m[1, 1].item() == pytest.approx(dt3 / 6)
    assert torch.equal(m, torch.tril(m))  # causal


def test_a_profile_already_at_the_current_state_is_kept() -> None:
    # constant speed from a0 = 0, and constant acceleration from a0 = 1 m/s^2: zero jerk, nothing to change
    for v0, a0 in ((10.0, 0.0), (4.0, 1.0)):
        ref = (v0 * TIMES + 0.5 * a0 * TIMES * TIMES)[None]
        s = smooth_arclength(ref, torch.tensor([v0]), torch.tensor([a0]), weights(), DT)
        assert torch.allclose(s, ref, atol=1e-6)


def test_braking_onset_starts_from_the_current_acceleration() -> None:
    ref = braking(10.0, 3.0)  # the plan brakes at -3 m/s^2 from now, while the ego's acceleration is 0
    s = smooth_arclength(ref, torch.tensor([10.0]), torch.tensor([0.0]), weights(), DT)
    _, a, j = derivatives(s)
    _, a_ref, _ = derivatives(ref)
    # the reference's speed at 1 s (what the LQR tracker follows) is 7 m/s; the smoothed plan eases into it
    assert a_ref[0, 0].item() == pytest.approx(-3.0, abs=1e-6)
    assert a[0, 0].item() > -1.0
    assert float(j[0, :9].abs().max()) < 4.0  # onset jerk: the reference has (0 - (-3)) / dt = 30 m/s^3
    assert float(s[0, 9] - ref[0, 9]) > 0.3  # it brakes later ...
    assert float((s - ref)[0, -1].abs()) < 4.0  # ... and catches up with the stop by the end
    assert torch.all(s[:, 1:] >= s[:, :-1])  # never backwards
    slow = smooth_arclength(ref, torch.tensor([10.0]), torch.tensor([0.0]), weights(), DT, lower_s=ref)
    assert float((slow - ref).min()) >= 0.0
    assert derivatives(slow)[1][0, 0].item() > -1.0  # a braking onset is still eased under the lower bound
    start = (0.5 * 2.0 * TIMES * TIMES)[None]  # a start from standstill at 2 m/s^2, a0 = 0: never slowed
    assert torch.allclose(smooth_arclength(start, torch.tensor([0.0]), torch.tensor([0.0]), weights(), DT,
                                           lower_s=start), start, atol=0.05)
    assert float((smooth_arclength(start, torch.tensor([0.0]), torch.tensor([0.0]), weights(), DT)
                  - start)[0, 9]) < -0.1  # without the lower bound the start is eased (slower)


def test_upper_bound_is_kept_exactly_and_the_onset_still_eased() -> None:
    ref = braking(10.0, 3.0)
    upper = ref + 0.8  # the collision constraint's limit: 0.8 m of slack over the reference
    s = smooth_arclength(ref, torch.tensor([10.0]), torch.tensor([0.0]), weights(), DT, upper_s=upper)
    assert float((s - upper).max()) <= 1e-6
    free = smooth_arclength(ref, torch.tensor([10.0]), torch.tensor([0.0]), weights(), DT)
    assert float((free - upper).max()) > 0.1  # without the bound it would overshoot it
    _, a, _ = derivatives(s)
    assert a[0, 0].item() > -2.0  # still eased compared with the reference's -3
    # an infinite limit changes nothing
    inf = torch.full_like(ref, float("inf"))
    assert torch.allclose(smooth_arclength(ref, torch.tensor([10.0]), torch.tensor([0.0]), weights(), DT, inf), free)


def test_batch_rows_are_independent() -> None:
    refs = torch.cat([braking(10.0, 3.0), (5.0 * TIMES)[None]], dim=0)
    v0, a0 = torch.tensor([10.0, 5.0]), torch.tensor([0.0, 0.0])
    both = smooth_arclength(refs, v0, a0, weights(), DT)
    for i in range(2):
        one = smooth_arclength(refs[i:i + 1], v0[i:i + 1], a0[i:i + 1], weights(), DT)
        assert torch.allclose(both[i:i + 1], one, atol=1e-9)


def plan_from_arclength(s: torch.Tensor, curve_radius_m: float = 30.0) -> torch.Tensor:
    """[1, 1 + T, 4] rear-axle plan on a circle of the given radius (x, y, cos, sin), frame 0 at the origin."""
    s = torch.cat([torch.zeros(1, 1, dtype=s.dtype), s], dim=1)
    th = s / curve_radius_m
    x, y = curve_radius_m * torch.sin(th), curve_radius_m * (1 - torch.cos(th))
    return torch.stack([x, y, torch.cos(th), torch.sin(th)], dim=-1).float()


def ego_batch(v0: float, a0: float):
    ego = torch.zeros(1, len(EgoChannel))
    ego[0, EgoChannel.COS], ego[0, EgoChannel.VX], ego[0, EgoChannel.AX] = 1.0, v0, a0
    return {"ego_current": ego}


def test_smoother_keeps_the_path_and_the_current_frame() -> None:
    smoother = SpeedSmoother(SpeedSmoothingConfig(enabled=True), FEAT)
    plan = plan_from_arclength(braking(10.0, 3.0))
    out = smoother.apply(plan, ego_batch(10.0, 0.0))
    assert torch.equal(out[:, 0], plan[:, 0])
    r = (out[0, 1:, 0] ** 2 + (out[0, 1:, 1] - 30.0) ** 2).sqrt()
    assert float((r - 30.0).abs().max()) < 0.02  # still on the 30 m circle (chords of 1 m steps)
    assert float(out[0, 10, 0]) > float(plan[0, 10, 0]) + 0.2  # later braking along it
    heading = torch.atan2(out[0, 1:, 3], out[0, 1:, 2])
    assert torch.all(heading[1:] >= heading[:-1] - 1e-5)  # headings follow the curve, no reversal


def test_standstill_plans_and_nan_states_are_safe() -> None:
    smoother = SpeedSmoother(SpeedSmoothingConfig(enabled=True, standstill_m=0.5), FEAT)
    plan = plan_from_arclength(torch.full((1, T), 0.3, dtype=torch.float64))  # moves 0.3 m in total
    assert torch.equal(smoother.apply(plan, ego_batch(0.4, 0.0)), plan)
    moving = plan_from_arclength((8.0 * TIMES)[None])
    out = smoother.apply(moving, ego_batch(float("nan"), float("nan")))  # NaN speed / acceleration -> 0
    assert torch.isfinite(out).all()


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="onset_jerk_weight"):
        SpeedSmoothingConfig(onset_jerk_weight=0.0)
    with pytest.raises(ValueError, match="bound_iterations"):
        SpeedSmoothingConfig(bound_iterations=0)
    with pytest.raises(ValueError, match="SpeedSmoothingConfig"):
        SpeedSmoother(object(), FEAT)  # type: ignore[arg-type]


def test_sample_plans_keeps_the_eased_plan_only_where_the_collision_pass_finds_it_clear() -> None:
    from nuplan_pidimt.config import CollisionGuidanceConfig
    from nuplan_pidimt.inference import sample_plans
    from nuplan_pidimt.model.pidimt import current_state
    from nuplan_pidimt.postprocess.collision import CollisionGuidance
    from tests.helpers.ego import EGO_L, OFFSET, lone_ego, put_cone
    from tests.helpers.sampling import FEAT as TINY, StandIn, make_batch, tiny_cfg

    cfg = tiny_cfg(phnn=False)
    t_frames = TINY.future_steps  # 12 frames of 0.1 s
    k = torch.arange(0, t_frames + 1, dtype=torch.float32)
    plan = torch.zeros(3, TINY.num_decoded_agents, 1 + t_frames, 4)
    plan[:, 0, :, 0] = 1.0 * k - 0.015 * k * k  # the ego's x0 oracle: 10 m/s, braking at 3 m/s^2 from now
    plan[..., 2] = 1.0
    plan[:, 1:, :, 0] = 100.0
    model = StandIn(cfg, lambda x, t: model.normalizer.normalize_state(plan))
    batch = make_batch()
    batch["ego_current"][:] = 0.0
    batch["ego_current"][:, EgoChannel.COS] = 1.0
    batch["ego_current"][:, EgoChannel.VX] = 10.0
    lone_ego(batch, speed_mps=10.0)

    def ego_with(**stages: object) -> torch.Tensor:  # the ego plan with these post-processing stages
        return sample_plans(model, batch, steps=2, post=PostProcessing(**stages)).ego

    smoother = SpeedSmoother(SpeedSmoothingConfig(enabled=True, accept_headway_s=0.0), TINY)
    off = sample_plans(model, batch, steps=2)
    on = sample_plans(model, batch, steps=2, post=PostProcessing(smoother=smoother))
    # the same as smoothing the unsmoothed output by hand (frame 0 = the current state)
    cur = current_state(batch, cfg)[:, 0]  # [B, 4]
    ego = torch.cat([cur[:, None], torch.cat([off.ego[..., 0:2], torch.cos(off.ego[..., 2:3]),
                                              torch.sin(off.ego[..., 2:3])], dim=-1)], dim=1)
    by_hand = smoother.apply(ego, batch)[:, 1:]
    assert torch.allclose(on.ego[..., 0:2], by_hand[..., 0:2], atol=1e-4)
    assert float((on.ego[:, :5, 0] - off.ego[:, :5, 0]).min()) > 0.005  # braking eased in from a0 = 0
    assert float((on.ego[..., 0] - off.ego[..., 0]).min()) >= -1e-5  # never slower than the plan
    assert torch.equal(on.trajectories[:, 1:], off.trajectories[:, 1:])  # neighbours untouched
    disabled = SpeedSmoother(SpeedSmoothingConfig(enabled=False), TINY)
    assert torch.equal(ego_with(smoother=disabled), off.ego)
    # the collision pass runs after it: a cone just beyond the plan's own stop is still respected
    put_cone(batch, 12.0)
    g = CollisionGuidance(CollisionGuidanceConfig(enabled=True, margin_m=0.0, max_accel_mps2=None), TINY)
    both = sample_plans(model, batch, steps=2, post=PostProcessing(collision=g, smoother=smoother))
    front = OFFSET + EGO_L / 2
    assert float(on.ego[..., 0].max()) > 12.0 - 0.25 - front + 0.01  # smoothed alone it would reach the cone
    assert float(both.ego[..., 0].max()) <= 12.0 - 0.25 - front + 1e-4
    # in the solver the constraint already made the network's path end before the cone, and the eased plan
    # never passes the path's end: it is clear and kept (braking eased)
    only = sample_plans(model, batch, steps=2, post=PostProcessing(collision=g))
    assert float((both.ego[:, :5, 0] - only.ego[:, :5, 0]).min()) > 0.005
    # constraint only after the PHNN: the eased plan runs into the cone, so the un-eased plan's pass is used
    after = CollisionGuidance(CollisionGuidanceConfig(enabled=True, margin_m=0.0, max_accel_mps2=None,
                                                      in_solver=False), TINY)
    assert torch.equal(ego_with(collision=after, smoother=smoother), ego_with(collision=after))
    # with no final pass (after_phnn=false) the eased plan is still checked: in the way -> the plan as sampled
    nowhere = CollisionGuidance(CollisionGuidanceConfig(enabled=True, margin_m=0.0, max_accel_mps2=None,
                                                        in_solver=False, after_phnn=False), TINY)
    assert torch.equal(ego_with(collision=nowhere, smoother=smoother), off.ego)
    put_cone(batch, 40.0)  # out of reach: the eased plan is kept as it is
    assert torch.allclose(ego_with(collision=nowhere, smoother=smoother), on.ego)
    kept = sample_plans(model, batch, steps=2, post=PostProcessing(collision=after, smoother=smoother))
    assert torch.allclose(kept.ego, on.ego)
    # every sample kept its eased plan, so the un-eased plan's pass was skipped: no delay, but one is reported
    assert kept.collision_delay is not None and float(kept.collision_delay.abs().max()) == 0.0
    # ... unless it must also keep 3 s of headway at 10 m/s (30 m more clearance): then the un-eased plan
    strict = SpeedSmoother(SpeedSmoothingConfig(enabled=True, accept_headway_s=3.0), TINY)  # the default is 1 s
    assert torch.equal(ego_with(collision=after, smoother=strict), ego_with(collision=after))


def test_onset_jerk_bound_is_met_and_leaves_feasible_plans_alone() -> None:
    onset_bound = torch.where(torch.arange(T, dtype=torch.float64) * DT < 1.0 - 1e-9, torch.tensor(2.0),
                              torch.tensor(float("inf")))
    light = torch.full((T,), 0.1, dtype=torch.float64)
    ref = braking(10.0, 3.0)  # -3 m/s^2 from now with a0 = 0: a jerk of 30 m/s^3 in the first interval
    s = smooth_arclength(ref, torch.tensor([10.0]), torch.tensor([0.0]), light, DT, iterations=8,
                         max_jerk=onset_bound)
    sp = torch.cat([torch.zeros(1, 1, dtype=s.dtype), s], dim=1)
    v = (sp[:, 1:] - sp[:, :-1]) / DT  # mean speed of each interval
    a = torch.cat([torch.zeros(1, 1, dtype=s.dtype), (v[:, 1:] - v[:, :-1]) / DT], dim=1)  # a0 = 0 first
    assert float(((a[:, 1:10] - a[:, :9]) / DT).abs().max()) <= 2.0 + 1e-3  # the bound, in the first second
    # hand check: a constant jerk of -2 m/s^3 from a0 = 0 gives v(1 s) = 10 - 2 / 2 = 9 m/s at most braking
    assert float((sp[0, 11] - sp[0, 9]) / 0.2) >= 9.0 - 0.02
    # a plan that already starts at the current acceleration with no jerk is returned as it is
    gentle = braking(10.0, 1.0)
    kept = smooth_arclength(gentle, torch.tensor([10.0]), torch.tensor([-1.0]), light, DT, iterations=8,
                            max_jerk=onset_bound)
    assert torch.allclose(kept, gentle, atol=1e-3)
    with pytest.raises(ValueError, match="onset_max_jerk_mps3"):
        SpeedSmoothingConfig(onset_max_jerk_mps3=0.0)
