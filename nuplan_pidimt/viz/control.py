"""Ego control signals of simulated runs (the paper's Fig. 5) and nuPlan's comfort bounds.

Per scenario and run, from the devkit's ``SimulationHistory`` (one ego state per 0.1 s step):

* ``lon_accel_mps2``: the logged rear-axle longitudinal acceleration
  (``ego_state.dynamic_car_state.rear_axle_acceleration_2d.x``);
* ``lon_jerk_mps3``: its finite difference over time (``numpy.gradient``: central differences, one-sided at the ends);
* ``steering_angle_rad``: the logged tire steering angle; ``steering_rate_radps``: its finite difference;
* ``yaw_rate_radps``: the finite difference of the unwrapped logged heading;
* ``nuplan_*``: what nuPlan's comfort metrics judge (its own extractors: Savitzky-Golay filtered centre
  acceleration, its jerk and the yaw rate), against :data:`COMFORT_BOUNDS`.
"""
from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

# nuPlan's comfort bounds (nuplan/planning/script/config/common/simulation_metric/low_level/*_statistics.yaml)
COMFORT_BOUNDS: Dict[str, float] = {
    "min_lon_accel": -4.05,  # [m/s^2] ego_lon_acceleration
    "max_lon_accel": 2.40,  # [m/s^2]
    "max_abs_lat_accel": 4.89,  # [m/s^2] ego_lat_acceleration
    "max_abs_lon_jerk": 4.13,  # [m/s^3] ego_lon_jerk
    "max_abs_mag_jerk": 8.37,  # [m/s^3] ego_jerk
    "max_abs_yaw_rate": 0.95,  # [rad/s] ego_yaw_rate
    "max_abs_yaw_accel": 1.93,  # [rad/s^2] ego_yaw_acceleration
}

SIGNALS = ("speed_mps", "lon_accel_mps2", "lon_jerk_mps3", "steering_angle_rad", "steering_rate_radps",
           "yaw_rate_radps", "nuplan_lon_accel_mps2", "nuplan_lon_jerk_mps3", "nuplan_yaw_rate_radps")


@dataclass
class ControlSeries:
    """One scenario under one run."""

    run: str
    token: str
    scenario_type: str
    iteration: np.ndarray  # [S]
    time_s: np.ndarray  # [S] since the scenario start
    signals: Dict[str, np.ndarray] = field(default_factory=dict)  # SIGNALS -> [S]


def finite_difference(values: np.ndarray, time_s: np.ndarray) -> np.ndarray:
    """d values / d t: central differences inside, one-sided at the ends (NaN for fewer than 2 samples)."""
    v = np.asarray(values, dtype=np.float64)
    if v.shape[0] < 2:
        return np.full(v.shape, np.nan)
    return np.gradient(v, np.asarray(time_s, dtype=np.float64))


def raw_signals(time_s: np.ndarray, heading: np.ndarray, speed: np.ndarray, lon_accel: np.ndarray,
                steering: np.ndarray) -> Dict[str, np.ndarray]:
    """The logged values and their finite differences (no devkit)."""
    return {"speed_mps": np.asarray(speed, dtype=np.float64),
            "lon_accel_mps2": np.asarray(lon_accel, dtype=np.float64),
            "lon_jerk_mps3": finite_difference(lon_accel, time_s),
            "steering_angle_rad": np.asarray(steering, dtype=np.float64),
            "steering_rate_radps": finite_difference(steering, time_s),
            "yaw_rate_radps": finite_difference(np.unwrap(np.asarray(heading, dtype=np.float64)), time_s)}


def nuplan_signals(ego_states: Sequence[Any]) -> Dict[str, np.ndarray]:
    """nuPlan's own comfort-metric extractors on the same ego states (NaN when too short for its filters)."""
    from nuplan.planning.metrics.utils.state_extractors import extract_ego_acceleration, extract_ego_jerk, \
        extract_ego_yaw_rate

    n = len(ego_states)
    out = {k: np.full(n, np.nan) for k in ("nuplan_lon_accel_mps2", "nuplan_lon_jerk_mps3", "nuplan_yaw_rate_radps")}
    states = list(ego_states)
    for key, fn, kw in (("nuplan_lon_accel_mps2", extract_ego_acceleration, {"acceleration_coordinate": "x"}),
                        ("nuplan_lon_jerk_mps3", extract_ego_jerk, {"acceleration_coordinate": "x"}),
                        ("nuplan_yaw_rate_radps", extract_ego_yaw_rate, {})):
        try:
            v = np.asarray(fn(states, **kw), dtype=np.float64)
        except Exception:  # noqa: BLE001 - e.g. fewer states than the filter window
            continue
        if v.shape == (n,):
            out[key] = v
    return out


def series_from_history(history: Any, run: str, token: str, scenario_type: str) -> ControlSeries:
    states = [s.ego_state for s in history.data]
    t_us = np.array([s.time_point.time_us for s in states], dtype=np.int64)
    time_s = (t_us - t_us[0]) * 1e-6 if len(t_us) else np.zeros(0)
    sig = raw_signals(time_s,
                      np.array([s.rear_axle.heading for s in states]),
                      np.array([s.dynamic_car_state.rear_axle_velocity_2d.x for s in states]),
                      np.array([s.dynamic_car_state.rear_axle_acceleration_2d.x for s in states]),
                      np.array([s.tire_steering_angle for s in states]))
    sig.update(nuplan_signals(states))
    return ControlSeries(run=run, token=token, scenario_type=scenario_type,
                         iteration=np.array([int(s.iteration.index) for s in history.data]), time_s=time_s,
                         signals=sig)


def write_timeseries_csv(series: Sequence[ControlSeries], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "token", "scenario_type", "iteration", "time_s", *SIGNALS])
        for s in series:
            for i in range(len(s.time_s)):
                w.writerow([s.run, s.token, s.scenario_type, int(s.iteration[i]), f"{s.time_s[i]:.6f}",
                            *[repr(float(s.signals[k][i])) for k in SIGNALS]])


def _absmax(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(np.max(np.abs(v))) if v.size else float("nan")


def summary_rows(series: Sequence[ControlSeries]) -> List[Dict[str, Any]]:
    """Per run and scenario: extremes of each signal and whether nuPlan's bounds hold (on its filtered values)."""
    b = COMFORT_BOUNDS
    rows = []
    for s in series:
        g = s.signals
        acc, jerk, yaw = g["nuplan_lon_accel_mps2"], g["nuplan_lon_jerk_mps3"], g["nuplan_yaw_rate_radps"]
        a = np.nan_to_num(acc)
        within = bool(np.all((a >= b["min_lon_accel"]) & (a <= b["max_lon_accel"]))
                      and np.all(np.abs(np.nan_to_num(jerk)) <= b["max_abs_lon_jerk"])
                      and np.all(np.abs(np.nan_to_num(yaw)) <= b["max_abs_yaw_rate"]))
        rows.append({
            "run": s.run, "token": s.token, "scenario_type": s.scenario_type, "steps": int(len(s.time_s)),
            "min_lon_accel_mps2": float(np.nanmin(g["lon_accel_mps2"])) if len(s.time_s) else float("nan"),
            "max_lon_accel_mps2": float(np.nanmax(g["lon_accel_mps2"])) if len(s.time_s) else float("nan"),
            "max_abs_lon_jerk_mps3": _absmax(g["lon_jerk_mps3"]),
            "max_abs_steering_angle_rad": _absmax(g["steering_angle_rad"]),
            "max_abs_steering_rate_radps": _absmax(g["steering_rate_radps"]),
            "max_abs_yaw_rate_radps": _absmax(g["yaw_rate_radps"]),
            "nuplan_max_abs_lon_jerk_mps3": _absmax(jerk),
            "nuplan_max_abs_yaw_rate_radps": _absmax(yaw),
            "nuplan_lon_accel_jerk_yaw_rate_within_bounds": within,
        })
    return rows


def write_rows_csv(rows: Sequence[Dict[str, Any]], path: Path) -> None:
    if not rows:
        Path(path).write_text("")
        return
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


# --- figures -----------------------------------------------------------------------------------------------------
RUN_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def _figure(w_in: float, h_in: float, rows: int, cols: int, dpi: int = 100) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


def _bound(ax: Any, values: Sequence[float], label: str) -> None:
    for i, v in enumerate(values):
        ax.axhline(v, color="#555555", linestyle=(0, (4, 3)), linewidth=0.9, label=label if i == 0 else None)


def plot_scenario(series: Sequence[ControlSeries], path: Path, dpi: int = 100) -> None:
    """Acceleration, jerk, steering angle and yaw rate over time, one line per run (the same scenario)."""
    b = COMFORT_BOUNDS
    fig, axes = _figure(7.0, 7.2, 4, 1, dpi)
    panels = [("lon_accel_mps2", "lon. accel. [m/s²]", [b["min_lon_accel"], b["max_lon_accel"]]),
              ("lon_jerk_mps3", "lon. jerk [m/s³]", [-b["max_abs_lon_jerk"], b["max_abs_lon_jerk"]]),
              ("steering_angle_rad", "steering angle [rad]", []),
              ("yaw_rate_radps", "yaw rate [rad/s]", [-b["max_abs_yaw_rate"], b["max_abs_yaw_rate"]])]
    for ax, (key, label, bounds) in zip(axes[:, 0], panels):
        for i, s in enumerate(series):
            ax.plot(s.time_s, s.signals[key], color=RUN_COLORS[i % len(RUN_COLORS)], linewidth=1.3, label=s.run)
        if bounds:
            _bound(ax, bounds, "nuPlan comfort bound")
        ax.set_ylabel(label, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="upper right", ncol=min(3, len(series) + 1))
    s0 = series[0]
    axes[0, 0].set_title(f"{s0.scenario_type}  {s0.token}", fontsize=9)
    fig.tight_layout()
    fig.savefig(str(path))


def _cdf(ax: Any, values: np.ndarray, color: str, label: str) -> None:
    v = np.sort(values[np.isfinite(values)])
    if v.size:
        ax.plot(v, np.arange(1, v.size + 1) / v.size, color=color, linewidth=1.4, label=label)


def plot_summary(series: Sequence[ControlSeries], path: Path, dpi: int = 100) -> None:
    """Over all scenarios of each run: distributions (CDF over steps) of |lon. jerk| and |yaw rate| (nuPlan's
    filtered values, its bounds drawn), |steering rate| and lon. acceleration."""
    b = COMFORT_BOUNDS
    runs = list(dict.fromkeys(s.run for s in series))
    fig, axes = _figure(8.0, 6.0, 2, 2, dpi)
    panels = [(axes[0, 0], "nuplan_lon_jerk_mps3", True, "|lon. jerk| [m/s³] (nuPlan filtered)",
               [b["max_abs_lon_jerk"]]),
              (axes[0, 1], "steering_rate_radps", True, "|steering rate| [rad/s] (no nuPlan bound)", []),
              (axes[1, 0], "nuplan_yaw_rate_radps", True, "|yaw rate| [rad/s] (nuPlan filtered)",
               [b["max_abs_yaw_rate"]]),
              (axes[1, 1], "nuplan_lon_accel_mps2", False, "lon. accel. [m/s²] (nuPlan filtered)",
               [b["min_lon_accel"], b["max_lon_accel"]])]
    for ax, key, absolute, label, bounds in panels:
        for i, run in enumerate(runs):
            parts = [s.signals[key] for s in series if s.run == run]
            v = np.concatenate(parts) if parts else np.zeros(0)
            n = sum(1 for s in series if s.run == run)
            _cdf(ax, np.abs(v) if absolute else v, RUN_COLORS[i % len(RUN_COLORS)], f"{run} ({n} sc.)")
        for j, x in enumerate(bounds):
            ax.axvline(x, color="#555555", linestyle=(0, (4, 3)), linewidth=0.9,
                       label="nuPlan comfort bound" if j == 0 else None)
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("fraction of steps", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    fig.savefig(str(path))


def load_series(log_path: Path, run: str, log: Optional[Any] = None) -> ControlSeries:
    """One simulation log -> :class:`ControlSeries`."""
    from nuplan_pidimt.viz.extract import load_log

    log = log if log is not None else load_log(log_path)
    sc = log.scenario
    return series_from_history(log.simulation_history, run, str(sc.token), str(sc.scenario_type))
