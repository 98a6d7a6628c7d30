"""Port-Hamiltonian guidance: energy conservation, constant-acceleration kinematics, autograd vs analytic grad H,
gradients to the MLPs, no_grad / inference_mode, a_wavg and the acceleration target, path re-injection."""
from __future__ import annotations

import math

import pytest
import torch

from nuplan_pidimt.config import FeatureConfig, PHNNConfig
from nuplan_pidimt.geometry.path import interpolate_path
from nuplan_pidimt.physics.phnn import PortHamiltonianGuidance, future_accel_target, plan_accel, window_mean_accel
from nuplan_pidimt.schema import AgentChannel

FEAT = FeatureConfig(past_frames=8, future_steps=12, num_neighbors=2, num_predicted_neighbors=1,
                     num_static_objects=1, num_lanes=2, lane_points=2, num_route_lanes=1)
D = 8
DT = 0.1


def make_phnn(**kw) -> PortHamiltonianGuidance:
    torch.manual_seed(0)
    learned = kw.pop("learned", False)
    cfg = PHNNConfig(mass_kg=kw.pop("mass_kg", 2.0), num_steps=kw.pop("num_steps", 5), hidden_dim=16,
                     learned_hamiltonian=learned)
    return PortHamiltonianGuidance(cfg, FEAT, D, **kw)


def make_batch(b: int = 2, speeds=None, accel: float = 0.0) -> dict:
    """Ego driving along +x; history speeds v_k = v_now - accel * (V-1-k) * dt (a linear ramp)."""
    v_frames = FEAT.past_frames
    ap = torch.zeros(b, FEAT.num_agents, v_frames, 11)
    speeds = [5.0] * b if speeds is None else speeds
    for i, v_now in enumerate(speeds):
        for k in range(v_frames):
            ap[i, 0, k, AgentChannel.VX] = v_now - accel * (v_frames - 1 - k) * DT
    ap[:, 0, :, AgentChannel.COS] = 1.0
    mask = torch.zeros(b, FEAT.num_agents, v_frames, dtype=torch.bool)
    mask[:, 0] = True
    return {"agents_past": ap, "agents_past_mask": mask}


def straight_plan(b: int, spacing_m: float = 0.5) -> torch.Tensor:
    k = torch.arange(FEAT.future_steps + 1, dtype=torch.float32)
    plan = torch.zeros(b, FEAT.future_steps + 1, 4)
    plan[..., 0] = k * spacing_m
    plan[..., 2] = 1.0
    return plan


def test_zero_force_conserves_energy_exactly() -> None:
    phnn = make_phnn()
    q0 = torch.zeros(3)
    p0 = torch.tensor([0.0, 4.0, 30.0])
    q, p = phnn.integrate(q0, p0, torch.zeros(3))
    energy = phnn.hamiltonian(q, p)  # [B, S + 1]
    assert torch.equal(energy, energy[:, :1].expand_as(energy))
    # and through forward with a_est = 0 overriding the MLP
    out = phnn(straight_plan(2), make_batch(2, [3.0, 7.0]), torch.randn(2, D), a_est=torch.zeros(2))
    e = phnn.hamiltonian(out.q, out.p)
    assert torch.equal(e, e[:, :1].expand_as(e))


def test_constant_acceleration_kinematics() -> None:
    # symplectic Euler with H = p^2/2m: p_s = m (v0 + s dt a), q_s = dt * sum_{j<s} p_j / m
    m, s_steps, v0, a = 2.0, 5, 4.0, 1.5
    phnn = make_phnn(mass_kg=m, num_steps=s_steps)
    with torch.no_grad():
        out = phnn(straight_plan(1), make_batch(1, [v0]), torch.zeros(1, D), a_est=torch.tensor([a]))
    for s in range(s_steps + 1):
        expected_q = DT * sum(v0 + j * DT * a for j in range(s))
        assert float(out.q[0, s]) == pytest.approx(expected_q, abs=1e-5)
        assert float(out.p[0, s]) == pytest.approx(m * (v0 + s * DT * a), abs=1e-5)
    # refined positions on the straight path: x = q, y = 0, heading along x
    traj = out.trajectory[0]
    assert torch.allclose(traj[1:s_steps + 1, 0], out.q[0, 1:], atol=1e-5)
    assert torch.allclose(traj[1:s_steps + 1, 1], torch.zeros(s_steps), atol=1e-6)
    assert torch.allclose(traj[1:, 2], torch.ones(FEAT.future_steps), atol=1e-6)
    # remainder shifted along the path: the plan's own spacing (0.5 m) continues after the segment
    assert torch.allclose(traj[s_steps + 1:, 0] - traj[s_steps:-1, 0], torch.full((FEAT.future_steps - s_steps,), 0.5),
                          atol=1e-5)
    assert torch.equal(traj[0], straight_plan(1)[0, 0])  # current state untouched


def test_autograd_grad_h_equals_analytic_for_kinetic_energy() -> None:
    phnn = make_phnn(mass_kg=3.0)
    q = torch.tensor([0.0, 1.0, 2.5])
    p = torch.tensor([-2.0, 0.5, 9.0])
    dq, dp = phnn.grad_hamiltonian(q, p)
    assert torch.equal(dq, torch.zeros(3))
    assert torch.allclose(dp, p / 3.0, rtol=1e-6)
    # the learned-H path (output layer zero-initialised) starts at the same gradients
    learned = make_phnn(mass_kg=3.0, learned=True)
    dq_l, dp_l = learned.grad_hamiltonian(q, p)
    assert torch.allclose(dq_l, dq, atol=1e-7) and torch.allclose(dp_l, dp, rtol=1e-6)
    # the analytic option agrees with autograd, and integrations agree
    analytic = make_phnn(mass_kg=3.0, gradient="analytic")
    qa, pa = analytic.integrate(torch.zeros(3), p.abs(), torch.tensor([1.0, -1.0, 0.5]))
    qb, pb = phnn.integrate(torch.zeros(3), p.abs(), torch.tensor([1.0, -1.0, 0.5]))
    assert torch.allclose(qa, qb, atol=1e-6) and torch.allclose(pa, pb, atol=1e-6)


def test_autograd_grad_of_a_learned_hamiltonian_matches_finite_differences() -> None:
    phnn = make_phnn(learned=True).double()
    torch.nn.init.normal_(phnn.hamiltonian_net[-1].weight, std=0.5)
    q = torch.tensor([0.3, 1.7], dtype=torch.float64)
    p = torch.tensor([2.0, 5.0], dtype=torch.float64)
    dq, dp = phnn.grad_hamiltonian(q, p)
    h = 1e-6
    fd_q = (phnn.hamiltonian(q + h, p) - phnn.hamiltonian(q - h, p)) / (2 * h)
    fd_p = (phnn.hamiltonian(q, p + h) - phnn.hamiltonian(q, p - h)) / (2 * h)
    assert torch.allclose(dq, fd_q, atol=1e-7) and torch.allclose(dp, fd_p, atol=1e-7)
    assert float(dq.detach().abs().max()) > 1e-4  # a real position dependence was tested


def test_gradients_reach_the_mlps() -> None:
    phnn = make_phnn(learned=True)
    torch.nn.init.normal_(phnn.hamiltonian_net[-1].weight, std=0.1)
    pooled = torch.randn(2, D, requires_grad=True)
    out = phnn(straight_plan(2), make_batch(2, [3.0, 6.0], accel=0.5), pooled)
    target = torch.randn_like(out.trajectory)
    ((out.trajectory - target) ** 2).sum().add(out.a_est.pow(2).sum()).backward()
    for name, param in list(phnn.accel_mlp.named_parameters()) + list(phnn.hamiltonian_net.named_parameters()):
        assert param.grad is not None and float(param.grad.abs().sum()) > 0, name
    assert pooled.grad is not None and float(pooled.grad.abs().sum()) > 0


@pytest.mark.parametrize("learned", [False, True])
def test_works_under_no_grad_and_inference_mode(learned: bool) -> None:
    phnn = make_phnn(learned=learned)
    if learned:
        torch.nn.init.normal_(phnn.hamiltonian_net[-1].weight, std=0.1)
    args = (straight_plan(2), make_batch(2, [3.0, 6.0], accel=-0.5), torch.randn(2, D))
    ref = phnn(*args)
    with torch.no_grad():
        out_ng = phnn(*args)
    with torch.inference_mode():
        out_im = phnn(*args)
    for out in (out_ng, out_im):
        assert torch.allclose(out.trajectory, ref.trajectory, atol=1e-6)
        assert not out.trajectory.requires_grad


def test_a_wavg_eq4_longitudinal_vector_and_masks() -> None:
    batch = make_batch(2, [5.0, 2.0], accel=1.2)
    n = 5  # 0.5 s / 0.1 s
    a = window_mean_accel(batch["agents_past"], batch["agents_past_mask"], n, DT)
    assert torch.allclose(a, torch.full((2,), 1.2), atol=1e-5)
    vec = window_mean_accel(batch["agents_past"], batch["agents_past_mask"], n, DT, mode="vector")
    assert torch.allclose(vec, torch.tensor([[1.2, 0.0], [1.2, 0.0]]), atol=1e-5)
    # heading rotated by 90 deg with the velocity: longitudinal value unchanged, vector rotates
    rot = {k: v.clone() for k, v in batch.items()}
    ap = rot["agents_past"]
    ap[:, 0, :, AgentChannel.VY] = ap[:, 0, :, AgentChannel.VX]
    ap[:, 0, :, AgentChannel.VX] = 0.0
    ap[:, 0, :, AgentChannel.COS], ap[:, 0, :, AgentChannel.SIN] = 0.0, 1.0
    assert torch.allclose(window_mean_accel(ap, rot["agents_past_mask"], n, DT), a, atol=1e-5)
    # an unobserved frame inside the window, with a garbage velocity: the two pairs touching it are skipped
    ap2 = batch["agents_past"].clone()
    mask2 = batch["agents_past_mask"].clone()
    ap2[:, 0, -3, AgentChannel.VX] = 100.0
    mask2[:, 0, -3] = False
    assert torch.allclose(window_mean_accel(ap2, mask2, n, DT), a, atol=1e-5)
    # only frames older than the window differ: no effect
    ap3 = batch["agents_past"].clone()
    ap3[:, 0, 0, AgentChannel.VX] = -50.0
    assert torch.allclose(window_mean_accel(ap3, batch["agents_past_mask"], n, DT), a, atol=1e-5)


def test_future_accel_target_is_exact_for_constant_acceleration() -> None:
    v0, a, t_steps = 3.0, -1.1, 12
    tt = torch.arange(1, t_steps + 1, dtype=torch.float64) * DT
    fut = torch.zeros(1, t_steps, 3, dtype=torch.float64)
    fut[0, :, 0] = v0 * tt + 0.5 * a * tt ** 2
    mask = torch.ones(1, t_steps, dtype=torch.bool)
    for s in (1, 5, 12):
        acc, ok = future_accel_target(fut, mask, torch.zeros(1, 2, dtype=torch.float64),
                                      torch.tensor([v0], dtype=torch.float64), s, DT)
        tol = 1e-9 if s < t_steps else abs(a) * DT / (2 * s * DT) + 1e-9  # backward difference at S = T
        assert bool(ok.all()) and float(acc) == pytest.approx(a, abs=tol)
    mask[0, 5] = False
    _, ok = future_accel_target(fut, mask, torch.zeros(1, 2, dtype=torch.float64),
                                torch.tensor([v0], dtype=torch.float64), 5, DT)
    assert not bool(ok.any())


def test_interpolate_path_on_an_l_shaped_polyline() -> None:
    xy = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 2.0]]])
    cs = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]]])
    pts, hdg = interpolate_path(xy, cs, torch.tensor([[0.5, 2.5, 4.0, 5.0, -1.0]]))
    assert torch.allclose(pts[0], torch.tensor([[0.5, 0.0], [2.0, 0.5], [2.0, 2.0], [2.0, 3.0], [-1.0, 0.0]]))
    r = 1 / math.sqrt(2)
    assert torch.allclose(hdg[0, 1], torch.tensor([r, r]), atol=1e-6)  # halfway between frame 2 and 3 headings
    assert torch.allclose(hdg[0, 3], torch.tensor([0.0, 1.0]))


def test_curved_plan_keeps_its_path() -> None:
    # a circular arc of radius 10 m; PHNN must move along it, not straight ahead ("shift" keeps every frame on it)
    phnn = make_phnn(num_steps=5, remainder="shift")
    theta = torch.arange(FEAT.future_steps + 1, dtype=torch.float32) * 0.08  # 0.8 m per frame
    plan = torch.stack([10 * torch.sin(theta), 10 - 10 * torch.cos(theta), torch.cos(theta), torch.sin(theta)],
                       -1)[None]
    with torch.no_grad():
        out = phnn(plan, make_batch(1, [6.0]), torch.zeros(1, D), a_est=torch.tensor([2.0]))
    radius = torch.linalg.norm(out.trajectory[0, :, 0:2] - torch.tensor([0.0, 10.0]), dim=-1)
    assert float((radius - 10.0).abs().max()) < 10 * (1 - math.cos(0.04)) + 1e-4  # at most the chord sag
    assert float(out.trajectory[0, 5, 0]) != pytest.approx(float(plan[0, 5, 0]), abs=1e-3)  # speed changed
    # the default remainder ("translate") keeps the refined segment itself on the arc and the plan continuous
    default = make_phnn(num_steps=5)
    assert default.remainder == "translate"
    with torch.no_grad():
        out = default(plan, make_batch(1, [6.0]), torch.zeros(1, D), a_est=torch.tensor([2.0]))
    radius = torch.linalg.norm(out.trajectory[0, :6, 0:2] - torch.tensor([0.0, 10.0]), dim=-1)
    assert float((radius - 10.0).abs().max()) < 10 * (1 - math.cos(0.04)) + 1e-4
    step = torch.linalg.norm(out.trajectory[0, 6, 0:2] - out.trajectory[0, 5, 0:2])
    assert float(step) == pytest.approx(float(torch.linalg.norm(plan[0, 6, 0:2] - plan[0, 5, 0:2])), abs=1e-5)


def test_masks_and_no_reverse() -> None:
    phnn = make_phnn(num_steps=5)
    q, p = phnn.integrate(torch.zeros(1), torch.tensor([2.0]), torch.tensor([3.0]), p_mask=torch.zeros(5))
    assert torch.equal(p, torch.full((1, 6), 2.0))  # p frozen by its mask
    q, p = phnn.integrate(torch.zeros(1), torch.tensor([2.0]), torch.tensor([3.0]), q_mask=torch.zeros(5))
    assert torch.equal(q, torch.zeros(1, 6))
    # hard braking stops the car instead of reversing it
    q, p = phnn.integrate(torch.zeros(1), torch.tensor([1.0]), torch.tensor([-100.0]))
    assert bool((p >= 0).all()) and bool((q[:, 1:] >= q[:, :-1]).all())
    rev = make_phnn(num_steps=5, allow_reverse=True)
    _, p_rev = rev.integrate(torch.zeros(1), torch.tensor([1.0]), torch.tensor([-100.0]))
    assert float(p_rev[0, -1].detach()) < 0


def test_a_est_is_bounded_and_validation_errors() -> None:
    phnn = make_phnn(max_accel_mps2=4.0)
    batch = make_batch(2, [5.0, 5.0], accel=50.0)
    a_est, _ = phnn.estimate_accel(batch, torch.zeros(2, D))
    assert bool((a_est.abs() <= 4.0).all())
    with pytest.raises(ValueError, match="step_dt_s"):
        PortHamiltonianGuidance(PHNNConfig(step_dt_s=0.2), FEAT, D)
    with pytest.raises(ValueError, match="num_steps"):
        PortHamiltonianGuidance(PHNNConfig(num_steps=20), FEAT, D)
    with pytest.raises(ValueError, match="analytic"):
        PortHamiltonianGuidance(PHNNConfig(num_steps=4, learned_hamiltonian=True), FEAT, D, gradient="analytic")
    with pytest.raises(ValueError, match="plan must be"):
        phnn(torch.zeros(2, 5, 4), batch, torch.zeros(2, D))


def test_remainder_modes() -> None:
    plan = straight_plan(1, spacing_m=0.5)
    plan[0, 11:, 1] = 0.2  # a lateral step beyond the refined reach (4 m) that the remainder must carry along
    batch, pooled, a = make_batch(1, [8.0]), torch.zeros(1, D), torch.tensor([0.0])
    outs = {}
    for mode in ("shift", "translate", "keep"):
        with torch.no_grad():
            outs[mode] = make_phnn(num_steps=5, remainder=mode)(plan, batch, pooled, a_est=a).trajectory[0]
    # the segment is the same in every mode: 0.8 m per frame at 8 m/s, on the path
    for traj in outs.values():
        assert torch.allclose(traj[1:6, 0], 0.8 * torch.arange(1, 6, dtype=torch.float32), atol=1e-5)
    assert torch.equal(outs["keep"][6:], plan[0, 6:])
    offset = outs["keep"][5, 0:2] - plan[0, 5, 0:2]  # (1.5, 0)
    assert torch.allclose(outs["translate"][6:, 0:2], plan[0, 6:, 0:2] + offset, atol=1e-5)
    assert torch.allclose(outs["translate"][6:, 2:], plan[0, 6:, 2:])
    with pytest.raises(ValueError, match="remainder"):
        make_phnn(remainder="blend")


def test_kinematic_path_projection_hand_computed() -> None:
    from nuplan_pidimt.geometry.path import kinematic_path

    r = 5.0
    xy = torch.tensor([[[0.0, 0.0], [1.0, 0.3], [0.5, -0.05], [2.0, -2.0], [6.0, 3.0], [4.0, 4.0]]])
    out = kinematic_path(xy, r)[0]
    b1 = r - math.sqrt(r * r - 1.0)  # 0.1010 m: the circle bound at x = 1 m
    b2 = r - math.sqrt(r * r - 4.0)  # 0.4174 m at x = 2 m
    assert torch.allclose(out[0], torch.zeros(2))
    assert torch.allclose(out[1], torch.tensor([1.0, b1]))  # lateral noise clamped
    assert torch.allclose(out[2], torch.tensor([1.0, -0.05]))  # backward step removed, y within its bound
    assert torch.allclose(out[3], torch.tensor([2.0, -b2]))
    assert torch.equal(out[4:], xy[0, 4:])  # from the first point at x >= R on: unchanged (a U-turn may follow)
    straight = torch.stack([torch.arange(6.0), torch.zeros(6)], dim=-1)[None]
    assert torch.equal(kinematic_path(straight, r), straight)  # a feasible path is left as it is
    # the same path seen from another frame (a route frame: the car at (3, -2), heading 30 degrees) projects to the
    # same points in that frame: the projection is taken from point 0's pose, not the frame's origin
    th = math.radians(30.0)
    rot = torch.tensor([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    moved = xy @ rot.T + torch.tensor([3.0, -2.0])
    got = kinematic_path(moved, r, torch.tensor([[math.cos(th), math.sin(th)]]))[0]
    assert torch.allclose(got, out @ rot.T + torch.tensor([3.0, -2.0]), atol=1e-5)


def test_phnn_places_frames_on_the_kinematic_path_when_configured() -> None:
    # a plan whose first frame carries 0.5 m of lateral noise: the raw path sends the refined frames sideways
    t = torch.arange(FEAT.future_steps + 1, dtype=torch.float32)
    plan = torch.stack([t * 0.6, torch.zeros_like(t), torch.ones_like(t), torch.zeros_like(t)], -1)[None].clone()
    plan[0, 1, 1] = 0.5
    batch, pooled, a = make_batch(1, [6.0]), torch.zeros(1, D), torch.tensor([0.0])
    torch.manual_seed(0)
    cfg = PHNNConfig(mass_kg=2.0, num_steps=5, hidden_dim=16, path_min_turn_radius_m=5.0)
    proj = PortHamiltonianGuidance(cfg, FEAT, D)
    with torch.no_grad():
        raw_out = make_phnn(num_steps=5)(plan, batch, pooled, a_est=a).trajectory[0]
        proj_out = proj(plan, batch, pooled, a_est=a).trajectory[0]
    assert float(raw_out[1, 1]) == pytest.approx(0.6 * 0.5 / math.sqrt(0.61), abs=1e-5)  # 0.6 m towards (0.6, 0.5)
    bound = 5.0 - math.sqrt(25.0 - 0.36)
    assert float(proj_out[1, 1]) == pytest.approx(bound, abs=1e-4)  # the first frame at the circle bound
    assert float(proj_out[1, 0]) == pytest.approx(math.sqrt(0.36 - bound ** 2), abs=1e-4)  # 0.6 m along the path
    with pytest.raises(ValueError, match="path_min_turn_radius_m"):
        PHNNConfig(path_min_turn_radius_m=0.0)


def test_the_model_guides_with_the_closed_form_gradient_and_the_same_plans_as_autograd() -> None:
    """PiDiMT builds its PHNN with the closed-form grad H for H = p^2/2m (autograd only for a learned H); the
    guided plans are those of the autograd path to float rounding, and training gradients reach the same inputs."""
    import dataclasses

    from nuplan_pidimt.model.pidimt import PiDiMT
    from nuplan_pidimt.model.testing import tiny_config

    model = PiDiMT(tiny_config())
    assert model.phnn.gradient == "analytic"
    learned = PiDiMT(dataclasses.replace(tiny_config(), phnn=dataclasses.replace(tiny_config().phnn,
                                                                                learned_hamiltonian=True)))
    assert learned.phnn.gradient == "autograd"
    plan, batch, pooled = straight_plan(3, 0.7), make_batch(3, [2.0, 6.0, 11.0], accel=0.8), torch.randn(3, D)
    fast = make_phnn(num_steps=5, gradient="analytic")
    ref = make_phnn(num_steps=5)
    with torch.no_grad():
        a, b = fast(plan, batch, pooled), ref(plan, batch, pooled)
    torch.testing.assert_close(a.trajectory, b.trajectory, rtol=0.0, atol=1e-5)
    assert float((a.trajectory - plan).abs().max()) > 1e-3  # the guidance moved the plan
    p0 = torch.tensor([3.0, 8.0], requires_grad=True)
    qa, _ = fast.integrate(torch.zeros(2), p0, torch.tensor([1.0, -0.5]))
    (ga,) = torch.autograd.grad(qa.sum(), p0)
    qb, _ = ref.integrate(torch.zeros(2), p0, torch.tensor([1.0, -0.5]))
    (gb,) = torch.autograd.grad(qb.sum(), p0)
    torch.testing.assert_close(ga, gb, rtol=1e-6, atol=1e-7)


def test_set_num_steps_holds_a_standing_ego_for_the_longer_segment() -> None:
    # a stopped ego (v0 = 0, a_est = 0) under a backbone plan that creeps 0.05 m per frame: with S refined frames the
    # plan stands still for S frames, then the creep resumes (translate: from the standing pose)
    plan = straight_plan(1, spacing_m=0.05)
    batch, pooled, a = make_batch(1, [0.0]), torch.zeros(1, D), torch.tensor([0.0])
    phnn = make_phnn(num_steps=5, remainder="translate")
    for s_steps in (5, 9):
        phnn.set_num_steps(s_steps)
        assert phnn.q_mask.shape == phnn.p_mask.shape == (s_steps,)
        with torch.no_grad():
            traj = phnn(plan, batch, pooled, a_est=a).trajectory[0]
        assert torch.equal(traj[1:s_steps + 1, 0], torch.zeros(s_steps))
        rest = FEAT.future_steps - s_steps  # frame s_steps + k sits k creep steps ahead of the standing pose
        assert torch.allclose(traj[s_steps + 1:, 0], 0.05 * torch.arange(1, rest + 1, dtype=torch.float32),
                              atol=1e-6)
    for bad in (0, FEAT.future_steps + 1, 2.0, True):
        with pytest.raises(ValueError, match="num_steps"):
            phnn.set_num_steps(bad)


def test_rest_steps_lengthen_the_segment_only_for_an_ego_at_rest() -> None:
    # two egos under the same creeping plan (0.05 m per frame): one at rest (0.1 m/s < 0.2), one at 3 m/s
    plan = straight_plan(2, spacing_m=0.05)
    batch, pooled, a = make_batch(2, [0.1, 3.0]), torch.zeros(2, D), torch.tensor([0.0])
    phnn = make_phnn(num_steps=5, remainder="translate")
    with torch.no_grad():
        before = phnn(plan, batch, pooled, a_est=a).trajectory
        phnn.set_rest_steps(9, rest_speed_mps=0.2)
        after = phnn(plan, batch, pooled, a_est=a)
    assert torch.equal(after.trajectory[1], before[1])  # moving: the S = 5 segment as before
    assert after.q.shape == (2, 6)  # q / p stay the S-step segment's
    # at rest, 0.1 m/s for 9 frames (x = 0.01 k), then the plan's 0.05 m per frame from there
    x = after.trajectory[0, 1:, 0]
    assert torch.allclose(x[:9], 0.01 * torch.arange(1, 10, dtype=torch.float32), atol=1e-6)
    assert torch.allclose(x[9:], 0.09 + 0.05 * torch.arange(1, FEAT.future_steps - 8, dtype=torch.float32),
                          atol=1e-6)
    for bad in ({"rest_steps": 0}, {"rest_steps": FEAT.future_steps + 1}, {"rest_steps": 3, "rest_speed_mps": 0.0},
                {"rest_steps": 3, "rest_speed_mps": float("nan")}):
        with pytest.raises(ValueError, match="rest_s"):
            phnn.set_rest_steps(**bad)
    phnn.set_rest_steps(None)
    with torch.no_grad():
        assert torch.equal(phnn(plan, batch, pooled, a_est=a).trajectory, before)


def test_rest_max_travel_keeps_s_for_a_resting_ego_whose_plan_drives_off() -> None:
    # both egos at rest; plan 0 creeps 0.05 m per frame (0.6 m in all), plan 1 drives off at 1 m per frame (12 m)
    plan = torch.cat([straight_plan(1, spacing_m=0.05), straight_plan(1, spacing_m=1.0)])
    batch, pooled, a = make_batch(2, [0.0, 0.0]), torch.zeros(2, D), torch.tensor([0.0])
    phnn = make_phnn(num_steps=5, remainder="translate")
    with torch.no_grad():
        before = phnn(plan, batch, pooled, a_est=a).trajectory
        phnn.set_rest_steps(9, rest_max_travel_m=5.0)
        after = phnn(plan, batch, pooled, a_est=a).trajectory
    assert torch.equal(after[1], before[1])  # travels 12 m >= 5 m: a start, S = 5 as before
    assert torch.equal(after[0, 1:10, 0], torch.zeros(9))  # creeps 0.6 m < 5 m: held for 9 frames
    with pytest.raises(ValueError, match="rest_max_travel_m"):
        phnn.set_rest_steps(9, rest_max_travel_m=-1.0)


def braking_plan(v0_mps: float, a_mps2: float) -> torch.Tensor:
    """[1, 1 + T, 4] along +x with x(t) = v0 t + a t^2 / 2 (frame 0 = now)."""
    t = torch.arange(FEAT.future_steps + 1, dtype=torch.float32) * DT
    plan = torch.zeros(1, FEAT.future_steps + 1, 4)
    plan[..., 0] = v0_mps * t + 0.5 * a_mps2 * t * t
    plan[..., 2] = 1.0
    return plan


def test_plan_accel_is_the_constant_acceleration_of_the_plan() -> None:
    # x = 3 t - t^2 (a = -2 m/s^2) fits exactly; the fit uses the first S frames only
    plan = braking_plan(3.0, -2.0)
    plan[:, 6:, 0] = 100.0  # frames after S = 5 do not enter
    assert plan_accel(plan, torch.tensor([3.0]), 5, DT).item() == pytest.approx(-2.0, abs=1e-4)
    # from 3 m/s a plan that stands still (x = 0): c - v0 t = -3 t, a = 2 sum(-3 t^3) / sum(t^4)
    t = torch.arange(1, 6, dtype=torch.float64) * DT
    expect = float(2.0 * (-3.0 * t ** 3).sum() / (t ** 4).sum())
    assert plan_accel(straight_plan(1, 0.0), torch.tensor([3.0]), 5, DT).item() == pytest.approx(expect, rel=1e-5)
    with pytest.raises(ValueError, match="num_steps"):
        plan_accel(plan, torch.tensor([3.0]), FEAT.future_steps + 1, DT)


def test_plan_brake_bounds_the_force_by_a_stop_plans_braking() -> None:
    # ego 0 at 3 m/s under a plan braking at -2 m/s^2 (2.16 m in 1.2 s, a stop plan below 5 m); ego 1 at 3 m/s
    # under a plan driving off at 1 m per frame (12 m). a_est = +1 for both.
    plan = torch.cat([braking_plan(3.0, -2.0), straight_plan(1, spacing_m=1.0)])
    batch, pooled, a = make_batch(2, [3.0, 3.0]), torch.zeros(2, D), torch.tensor([1.0])
    phnn = make_phnn(num_steps=5, remainder="translate")
    with torch.no_grad():
        before = phnn(plan, batch, pooled, a_est=a)
        phnn.set_plan_brake(5.0)
        after = phnn(plan, batch, pooled, a_est=a)
    assert torch.equal(after.trajectory[1], before.trajectory[1])  # drives off: a_est as before
    assert torch.equal(after.a_est, before.a_est)  # a_est stays the network's estimate
    # stop plan: symplectic Euler under a = min(1, -2) = -2, q_s = s dt v0 + dt^2 a s (s - 1) / 2
    s_idx = torch.arange(6, dtype=torch.float32)
    q_expect = s_idx * DT * 3.0 + DT * DT * -2.0 * s_idx * (s_idx - 1) / 2
    assert torch.allclose(after.q[0], q_expect, atol=1e-5)
    assert torch.allclose(before.q[0], s_idx * DT * 3.0 + DT * DT * 1.0 * s_idx * (s_idx - 1) / 2, atol=1e-5)
    # an a_est that brakes harder than the plan is kept
    with torch.no_grad():
        hard = phnn(plan, batch, pooled, a_est=torch.tensor([-3.0]))
    assert torch.allclose(hard.q[0], s_idx * DT * 3.0 + DT * DT * -3.0 * s_idx * (s_idx - 1) / 2, atol=1e-5)
    # a stop plan braking at -5 m/s^2 is followed down to the comfortable bound only (default 3 m/s^2)
    harsh = torch.cat([braking_plan(3.0, -5.0), straight_plan(1, spacing_m=1.0)])
    with torch.no_grad():
        bounded = phnn(harsh, batch, pooled, a_est=a)
    assert torch.allclose(bounded.q[0], s_idx * DT * 3.0 + DT * DT * -3.0 * s_idx * (s_idx - 1) / 2, atol=1e-5)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="plan_brake_max_travel_m"):
            phnn.set_plan_brake(bad)
    with pytest.raises(ValueError, match="plan_brake_max_decel_mps2"):
        phnn.set_plan_brake(5.0, max_decel_mps2=0.0)
    phnn.set_plan_brake(None)
    with torch.no_grad():
        assert torch.equal(phnn(plan, batch, pooled, a_est=a).trajectory, before.trajectory)


def test_path_radius_keeps_a_slow_egos_segment_from_walking_back_along_the_plan() -> None:
    # the backbone's first two frames step back (x = -0.2, -0.1), then the plan drives on at 0.1 m per frame;
    # an ego at 1 m/s with a_est = 0 covers 0.1 m per frame of arc length
    plan = straight_plan(1, spacing_m=0.1)
    plan[0, 1:, 0] -= 0.3
    batch, pooled, a = make_batch(1, [1.0]), torch.zeros(1, D), torch.tensor([0.0])
    phnn = make_phnn(num_steps=5, remainder="translate")
    with torch.no_grad():
        raw = phnn(plan, batch, pooled, a_est=a).trajectory[0, 1:6, 0]
        phnn.set_path_min_turn_radius(5.0)
        fwd = phnn(plan, batch, pooled, a_est=a).trajectory[0, 1:6, 0]
    # raw path: arc length 0.1 k from the origin walks back to -0.2 first (0.2 m back), then forward
    assert torch.allclose(raw, torch.tensor([-0.1, -0.2, -0.1, 0.0, 0.1]), atol=1e-5)
    # forward path: x is the running maximum of max(x, 0), so the points behind the ego sit at the origin and
    # the same arc lengths lie ahead of it
    assert torch.allclose(fwd, torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5]), atol=1e-5)
    assert bool((fwd[1:] >= fwd[:-1]).all())
    for bad in (0.0, -2.0, float("nan")):
        with pytest.raises(ValueError, match="path_min_turn_radius_m"):
            phnn.set_path_min_turn_radius(bad)
    phnn.set_path_min_turn_radius(None)
    with torch.no_grad():
        assert torch.allclose(phnn(plan, batch, pooled, a_est=a).trajectory[0, 1:6, 0], raw)
