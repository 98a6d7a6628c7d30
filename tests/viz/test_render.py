"""`pidimt render`'s drawing, read back by colour: a hand-made run (no devkit) is rendered and the pixels are
checked against the world coordinates (ego position and heading, plan, traffic lights, expert and driven paths,
proposals, predictions, the GIF's frames)."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("matplotlib")
PIL = pytest.importorskip("PIL")
from PIL import Image  # noqa: E402

from nuplan_pidimt.viz.draw import COLORS, SceneRenderer, hex_rgb, world_to_pixel, write_gif  # noqa: E402
from nuplan_pidimt.viz.render import chosen_steps  # noqa: E402
from nuplan_pidimt.viz.scene import AGENT_VEHICLE, LIGHT_GREEN, LIGHT_RED, Frame, MapGeometry, ScenarioRun, \
    box_corners  # noqa: E402

EGO_L, EGO_W, REAR_TO_CENTER = 5.176, 2.297, 1.461
HEADING = 0.3


def _ego_center(x: float, y: float, h: float) -> np.ndarray:
    return np.array([x + REAR_TO_CENTER * np.cos(h), y + REAR_TO_CENTER * np.sin(h)])


def make_run(steps: int = 12) -> ScenarioRun:
    d = np.array([np.cos(HEADING), np.sin(HEADING)])
    n = np.array([-d[1], d[0]])
    line = np.array([100.0, 200.0]) + np.linspace(-60, 120, 50)[:, None] * d
    lane = [np.concatenate([line + 1.8 * n, (line - 1.8 * n)[::-1]])]
    red_line = np.array([[120.0, 185.0], [140.0, 175.0]])
    green_line = np.array([[90.0, 225.0], [70.0, 240.0]])
    geo = MapGeometry(drivable=[[np.concatenate([line + 8 * n, (line - 8 * n)[::-1]])]], lanes=[lane],
                      lane_centerlines=[line], connectors=[], connector_centerlines=[red_line, green_line],
                      connector_ids=["7", "8"],
                      crosswalks=[[np.array([[150, 210], [154, 210], [154, 230], [150, 230.0]])]],
                      stop_lines=[])
    frames = []
    for k in range(steps):
        x, y = np.array([100.0, 200.0]) + 1.0 * k * d
        c = _ego_center(x, y, HEADING)
        s = np.linspace(0, 30, 16)
        plan = np.array([x, y]) + s[:, None] * d + (0.004 * s ** 2)[:, None] * n  # bends left
        agent = box_corners(*(np.array([x, y]) + 25 * d - 3.5 * n), HEADING, 4.5, 1.9)
        props = np.stack([np.array([x, y]) + s[:, None] * d + off * n for off in (-2.0, 0.0, 2.0)])
        preds = (np.array([x, y]) + 25 * d - 3.5 * n + s[:, None] * d)[None]
        frames.append(Frame(iteration=k, time_s=0.1 * k, ego_pose=np.array([x, y, HEADING]),
                            ego_corners=box_corners(c[0], c[1], HEADING, EGO_L, EGO_W), speed_mps=10.0,
                            agents_corners=agent[None], agents_kind=np.array([AGENT_VEHICLE]), plan=plan,
                            lights={"7": LIGHT_RED, "8": LIGHT_GREEN}, neighbours=preds, proposals=props, chosen=0,
                            model_plan=plan + 0.5 * n))
    expert = np.array([100.0, 200.0]) + np.linspace(0, 20, 30)[:, None] * d - 2.5 * n
    return ScenarioRun(token="abc123", scenario_type="test_type", log_name="log", map_name="map", planner_name="P",
                       frames=frames, map=geo, expert_path=expert, score=0.25)


def mask_of(img: np.ndarray, color: str, tol: int = 6) -> np.ndarray:
    return np.all(np.abs(img.astype(int) - hex_rgb(color).astype(int)) <= tol, axis=-1)


def near(mask: np.ndarray, px: np.ndarray, r: int = 2) -> np.ndarray:
    """For each (col, row) in px: is a True pixel of mask within r px."""
    h, w = mask.shape
    out = []
    for c, rr in np.round(px).astype(int):
        win = mask[max(rr - r, 0):min(rr + r + 1, h), max(c - r, 0):min(c + r + 1, w)]
        out.append(bool(win.any()))
    return np.array(out)


@pytest.fixture(scope="module")
def run():
    return make_run()


@pytest.fixture(scope="module")
def renderer(run):
    return SceneRenderer(run, size_px=640, radius_m=40.0, legend=False)


def test_ego_pixels_sit_at_the_logged_pose_with_its_heading(run, renderer):
    k = 7
    img, extent = renderer.frame_image(k)
    f = run.frames[k]
    # the following view, computed here from the logged pose: centred 0.35 x 40 m ahead of the ego centre
    c = _ego_center(*f.ego_pose)
    centre = c + 0.35 * 40.0 * np.array([np.cos(HEADING), np.sin(HEADING)])
    assert extent == pytest.approx((centre[0] - 40, centre[0] + 40, centre[1] - 40, centre[1] + 40))
    ego = mask_of(img, COLORS["ego"])
    rows, cols = np.nonzero(ego)
    expected = world_to_pixel(c, extent, (640, 640))
    assert np.hypot(cols.mean() - expected[0], rows.mean() - expected[1]) < 1.0
    assert ego.sum() == pytest.approx(EGO_L * EGO_W * 8.0 ** 2, rel=0.15)  # 8 px per m
    # principal axis of the ego pixels = the heading (image rows grow downwards)
    cov = np.cov(np.stack([cols - cols.mean(), -(rows - rows.mean())]))
    axis = np.linalg.eigh(cov)[1][:, -1]
    ang = np.arctan2(axis[1], axis[0])
    assert min(abs(ang - HEADING), abs(ang - HEADING + np.pi), abs(ang - HEADING - np.pi)) < 0.05


def test_plan_is_drawn_in_its_colour_along_the_plan(run, renderer):
    k = 3
    img, extent = renderer.frame_image(k)
    plan_mask = mask_of(img, COLORS["plan"])
    px = world_to_pixel(run.frames[k].plan, extent, (640, 640))
    ego_px = world_to_pixel(run.frames[k].ego_corners.mean(axis=0), extent, (640, 640))
    beyond = np.hypot(*(px - ego_px).T) > 30  # the ego box is drawn over the plan's start
    assert beyond.sum() >= 8
    assert near(plan_mask, px[beyond]).all()
    # and nowhere else: every plan-coloured pixel is within 3 px of the plan polyline
    rows, cols = np.nonzero(plan_mask)
    dense = world_to_pixel(np.concatenate([np.linspace(a, b, 20) for a, b in zip(run.frames[k].plan[:-1],
                                                                                  run.frames[k].plan[1:])]),
                           extent, (640, 640))
    d = np.min(np.hypot(cols[:, None] - dense[None, :, 0], rows[:, None] - dense[None, :, 1]), axis=1)
    assert d.max() < 3.0


def test_traffic_lights_colour_their_connectors(run, renderer):
    img, extent = renderer.frame_image(0)
    m = run.map
    red = world_to_pixel(np.linspace(*m.connector_centerlines[0], 10)[1:-1], extent, (640, 640))
    green = world_to_pixel(np.linspace(*m.connector_centerlines[1], 10)[1:-1], extent, (640, 640))
    inside = np.all((green > 3) & (green < 637), axis=1)
    green = green[inside]
    assert len(red) == 8 and len(green) >= 4
    assert near(mask_of(img, COLORS["light_red"]), red, 1).all()
    assert near(mask_of(img, COLORS["light_green"]), green, 1).all()
    assert not near(mask_of(img, COLORS["light_red"]), green, 1).any()


def test_agents_predictions_and_proposals(run, renderer):
    k = 5
    img, extent = renderer.frame_image(k)
    f = run.frames[k]
    agent_c = world_to_pixel(f.agents_corners[0].mean(axis=0), extent, (640, 640))
    assert mask_of(img, COLORS["vehicle"])[int(agent_c[1]), int(agent_c[0])]
    chosen = world_to_pixel(f.proposals[0][4:], extent, (640, 640))  # 2 m right of the plan (bends left)
    assert near(mask_of(img, COLORS["chosen"]), chosen).all()
    others = world_to_pixel(f.proposals[2][4:10], extent, (640, 640))  # 2 m left, before the plan reaches it
    assert near(mask_of(img, COLORS["proposal"], tol=20), others).mean() > 0.9
    pred = world_to_pixel(f.neighbours[0][6:], extent, (640, 640))  # beyond the agent box
    assert near(mask_of(img, COLORS["prediction"], tol=40), pred).mean() > 0.9


def test_overview_shows_the_driven_path_against_the_expert():
    run = make_run(40)
    r = SceneRenderer(run, size_px=640, radius_m=40.0, legend=False)
    img, extent = r.overview_image([11, 39])
    # from the first ego box to the second plan's start (the ego boxes and plans are drawn over the path)
    driven = world_to_pixel(np.linspace(run.ego_path[4], run.ego_path[10], 12), extent, (640, 640))
    assert near(mask_of(img, COLORS["driven"]), driven).all()
    expert = world_to_pixel(run.expert_path[3:-3], extent, (640, 640))
    assert near(mask_of(img, COLORS["expert"], tol=30), expert, 3).mean() > 0.7  # dashed
    ego = mask_of(img, COLORS["ego"])
    for k in (11, 39):
        c = world_to_pixel(run.frames[k].ego_corners.mean(axis=0), extent, (640, 640))
        assert ego[int(round(c[1])), int(round(c[0]))]


def test_gif_has_every_step_and_keeps_the_colours(run, tmp_path):
    r = SceneRenderer(run, size_px=240, radius_m=40.0, legend=False)
    frames = [r.frame_image(k) for k in range(len(run.frames))]
    path = tmp_path / "run.gif"
    write_gif([im for im, _ in frames], str(path))
    gif = Image.open(path)
    assert gif.n_frames == len(run.frames)
    gif.seek(9)
    img = np.asarray(gif.convert("RGB"))
    rows, cols = np.nonzero(mask_of(img, COLORS["ego"], tol=2))
    expected = world_to_pixel(run.frames[9].ego_corners.mean(axis=0), frames[9][1], (240, 240))
    assert np.hypot(cols.mean() - expected[0], rows.mean() - expected[1]) < 1.0


def test_render_json_and_files(run, tmp_path, monkeypatch):
    import nuplan_pidimt.viz.extract as extract
    from nuplan_pidimt.viz.render import render_log

    monkeypatch.setattr(extract, "scenario_run", lambda log, score=None, with_expert=True: run)
    info = render_log(tmp_path / "x.msgpack.xz", tmp_path / "out", steps=[0, -1], size_px=320, gif_size_px=160,
                      log=object())
    files = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert files == ["overview.png", "render.json", "run.gif", "step_0000.png", "step_0011.png"]
    saved = json.loads((tmp_path / "out" / "render.json").read_text())
    assert saved["token"] == "abc123" and saved["score"] == 0.25 and info["steps"] == 12
    step = next(i for i in saved["images"] if i.get("step") == 11)
    img = np.asarray(Image.open(tmp_path / "out" / "step_0011.png").convert("RGB"))
    c = world_to_pixel(run.frames[11].ego_corners.mean(axis=0), step["extent"], (320, 320))
    assert mask_of(img, COLORS["ego"])[int(round(c[1])), int(round(c[0]))]


@pytest.mark.parametrize("n, steps, every, expected", [(150, None, 5.0, [0, 50, 100, 149]),
                                                       (150, [0, 40, -1, 999], 5.0, [0, 40, 149]),
                                                       (3, None, 5.0, [0, 2]), (0, None, 5.0, [])])
def test_chosen_steps(n, steps, every, expected):
    assert chosen_steps(n, steps, every) == expected


def test_debug_recorder_keeps_global_positions_to_the_centimetre():
    from types import SimpleNamespace

    from nuplan_pidimt.nuplan.debug_record import PROPOSAL_STRIDE, PlanDebugRecorder
    from nuplan_pidimt.viz.extract import _xy

    pose = (664316.67, 3997140.16, np.pi / 2)  # heading north: ego x (forward) = global +y, ego y (left) = global -x
    plan = np.array([[1.0, 0.0, 0.0], [2.0, 0.5, 0.1]])
    neighbours = np.array([[[10.0, -2.0, 0.0], [11.0, -2.0, 0.0]]])
    proposals = pose[0] + np.zeros((3, 81, 3))
    proposals[..., 1] = pose[1] + np.arange(81) * 0.25
    result = SimpleNamespace(proposal_poses=proposals, best_index=1, proposal_kinds=np.array([0, 0, 1]),
                             scores=np.array([0.5, 0.9, 0.1]))
    rec = PlanDebugRecorder()
    rec.record(7, 123, pose, plan, neighbours, result)
    step = rec.by_iteration()[7]
    np.testing.assert_allclose(step.xy("model_plan"), [[pose[0], pose[1] + 1.0], [pose[0] - 0.5, pose[1] + 2.0]],
                               atol=1e-5)
    np.testing.assert_allclose(step.xy("neighbours")[0], [[pose[0] + 2.0, pose[1] + 10.0],
                                                          [pose[0] + 2.0, pose[1] + 11.0]], atol=1e-5)
    assert step.proposals.shape == (3, len(range(0, 81, PROPOSAL_STRIDE)), 2) and step.chosen == 1
    np.testing.assert_allclose(step.xy("proposals")[:, -1], [[pose[0], pose[1] + 20.0]] * 3, atol=1e-5)
    np.testing.assert_allclose(_xy(step, "neighbours"), step.xy("neighbours"))
    assert _xy(None, "neighbours") is None  # a step the planner did not record (fallback)
