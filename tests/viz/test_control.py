"""`pidimt plot control`'s numbers: the logged values pass through, the rates are the finite differences computed
here by hand; the CSVs hold exactly those numbers; the figures are drawn (no devkit)."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from nuplan_pidimt.viz.control import COMFORT_BOUNDS, SIGNALS, ControlSeries, finite_difference, raw_signals, \
    summary_rows, write_rows_csv, write_timeseries_csv


def _hand_derivative(v, t):
    out = [(v[1] - v[0]) / (t[1] - t[0])]
    out += [(v[i + 1] - v[i - 1]) / (t[i + 1] - t[i - 1]) for i in range(1, len(v) - 1)]
    out.append((v[-1] - v[-2]) / (t[-1] - t[-2]))
    return np.array(out)


def _series(run="a", token="tok", n=40, jerk_spike=0.0):
    t = np.arange(n) * 0.1
    accel = np.sin(t) + np.where(np.arange(n) == n // 2, jerk_spike, 0.0)
    heading = np.pi - 0.2 + 0.05 * t ** 2  # crosses +pi: the yaw rate must not see the wrap
    heading = np.arctan2(np.sin(heading), np.cos(heading))
    steering = 0.1 * np.cos(2 * t)
    sig = raw_signals(t, heading, 5 + t, accel, steering)
    sig.update({"nuplan_lon_accel_mps2": accel, "nuplan_lon_jerk_mps3": sig["lon_jerk_mps3"],
                "nuplan_yaw_rate_radps": sig["yaw_rate_radps"]})
    return ControlSeries(run, token, "some_type", np.arange(n), t, sig), (t, accel, heading, steering)


def test_rates_are_the_hand_computed_finite_differences():
    s, (t, accel, heading, steering) = _series()
    g = s.signals
    np.testing.assert_array_equal(g["lon_accel_mps2"], accel)
    np.testing.assert_array_equal(g["steering_angle_rad"], steering)
    np.testing.assert_allclose(g["lon_jerk_mps3"], _hand_derivative(accel, t), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g["steering_rate_radps"], _hand_derivative(steering, t), rtol=1e-12, atol=1e-12)
    unwrapped = np.pi - 0.2 + 0.05 * t ** 2
    np.testing.assert_allclose(g["yaw_rate_radps"], _hand_derivative(unwrapped, t), atol=1e-9)
    assert np.all(np.abs(g["yaw_rate_radps"]) < 1.0)  # no 2 pi jump at the wrap
    assert np.isnan(finite_difference(np.array([1.0]), np.array([0.0]))).all()


def test_csvs_hold_the_numbers(tmp_path):
    a, _ = _series("a", "tok")
    b, _ = _series("b", "tok", jerk_spike=1.0)
    write_timeseries_csv([a, b], tmp_path / "ts.csv")
    rows = list(csv.DictReader(open(tmp_path / "ts.csv")))
    assert len(rows) == 80 and list(rows[0])[:5] == ["run", "token", "scenario_type", "iteration", "time_s"]
    assert set(SIGNALS) <= set(rows[0])
    got = np.array([float(r["lon_accel_mps2"]) for r in rows if r["run"] == "a"])
    np.testing.assert_array_equal(got, a.signals["lon_accel_mps2"])  # repr round trip: exact
    got = np.array([float(r["lon_jerk_mps3"]) for r in rows if r["run"] == "b"])
    np.testing.assert_array_equal(got, b.signals["lon_jerk_mps3"])
    summary = summary_rows([a, b])
    write_rows_csv(summary, tmp_path / "summary.csv")
    back = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert [r["run"] for r in back] == ["a", "b"]
    assert float(back[0]["max_abs_lon_jerk_mps3"]) == pytest.approx(np.max(np.abs(a.signals["lon_jerk_mps3"])))
    # the spike of 1 m/s^2 in one step = +-5 m/s^3 central differences: over nuPlan's 4.13 bound
    assert back[0]["nuplan_lon_accel_jerk_yaw_rate_within_bounds"] == "True"
    assert back[1]["nuplan_lon_accel_jerk_yaw_rate_within_bounds"] == "False"
    assert float(back[1]["max_abs_lon_jerk_mps3"]) > COMFORT_BOUNDS["max_abs_lon_jerk"]


def test_figures_are_drawn(tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image

    from nuplan_pidimt.viz.control import RUN_COLORS, plot_scenario, plot_summary
    from nuplan_pidimt.viz.draw import hex_rgb

    a, _ = _series("a", "tok")
    b, _ = _series("b", "tok", jerk_spike=1.0)
    b.signals = {k: 2.0 * v + 0.3 for k, v in b.signals.items()}  # apart from a's lines
    plot_scenario([a, b], tmp_path / "sc.png")
    plot_summary([a, b], tmp_path / "sum.png")
    for name in ("sc.png", "sum.png"):
        img = np.asarray(Image.open(tmp_path / name).convert("RGB")).astype(int)
        for color in RUN_COLORS[:2]:  # one line per run, in its colour
            assert (np.abs(img - hex_rgb(color).astype(int)).max(axis=-1) <= 10).sum() > 100, (name, color)
