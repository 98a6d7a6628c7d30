# Defaults of the PDM-style rule refinement (nuplan_pidimt.refine.config.RefineConfig; tests check they are the
# same). Loaded with nuplan_pidimt.refine.load_refine_config; a planner's `refine` block overrides these fields.
# Values: PDM-Closed, State Transformer 2's recipe and the nuPlan devkit v1.2.2 (two-stage controller, closed-loop
# metric YAMLs). Agents are forecast at constant velocity (PDM-Closed).
mode: refine                  # refine (learned plan + rules) | refine_only (PDM-Closed-style baseline); in a planner
                              # its mode sets it (model_refine -> refine, refine_only -> refine_only)
dt_s: 0.1                     # [s] step of proposals, simulation and output
proposal_horizon_s: 4.0       # [s] simulated and scored
output_horizon_s: 8.0         # [s] returned trajectory (IDM continued past the scored horizon)
unknown_speed_limit_mps: 15.0 # [m/s] lanes without a limit
emergency_brake_ttc_s: 2.0    # [s] brake when the best proposal collides (at fault) within this time
emergency_decel_mps2: 4.0     # [m/s^2] deceleration of the emergency brake
tie_preference: learned       # equal scores: learned (raw plan > learned path > centerline) | rules (the reverse)
tie_tolerance: 0.0            # scores within this of the best count as equal (then the smallest lateral offset)
agent_forecast: constant_velocity  # constant_velocity (PDM-Closed) | lane_following (along their lanes)
idm:
  target_speed_fractions: [0.2, 0.4, 0.6, 0.8, 1.0]  # x lane speed limit
  min_gap_m: 1.0              # [m] s0
  headway_s: 1.5              # [s] T
  accel_max_mps2: 1.5         # [m/s^2] a
  decel_max_mps2: 3.0         # [m/s^2] b (also the clip of the IDM output)
  exponent: 4.0               # delta
tracker:                      # devkit lqr_tracker.yaml
  q_longitudinal: 10.0
  r_longitudinal: 1.0
  q_lateral: [1.0, 10.0, 0.0] # [lateral error, heading error, steering angle]
  r_lateral: 1.0
  discretization_time_s: 0.1  # [s]
  tracking_horizon: 10        # steps
  jerk_penalty: 0.0001
  curvature_rate_penalty: 0.01
  initial_curvature_penalty: 1.0e-10
  stopping_proportional_gain: 0.5
  stopping_velocity_mps: 0.2  # [m/s]
motion_model:                 # devkit KinematicBicycleModel defaults
  max_steering_angle_rad: 1.0471975511965976  # [rad] pi / 3
  accel_time_constant_s: 0.2  # [s]
  steering_angle_time_constant_s: 0.05  # [s]
proposals:
  centerline_lateral_offsets_m: [0.0]             # [m] refine mode
  refine_only_lateral_offsets_m: [-1.0, 0.0, 1.0] # [m] refine-only mode (PDM-Closed's 15 proposals)
  learned_lateral_offsets_m: [-1.0, 0.0, 1.0]     # [m] left positive
  include_raw_learned: true
  path_resolution_m: 0.5        # [m] path stations (IDM corridor occupancy)
  min_learned_path_length_m: 2.0  # [m] shorter learned paths become a ray along the ego heading
scoring:
  agent_collision_multiplier: 0.0      # vehicles, pedestrians, bicycles (devkit: 0 allowed)
  static_collision_multiplier: 0.5     # static objects (devkit: 1 allowed -> 1 - 1/2)
  red_light_collision_multiplier: 0.0
  stopped_speed_threshold_mps: 0.05    # [m/s]
  behind_angle_deg: 150.0              # [deg]
  drivable_area_tolerance_m: 0.3       # [m] devkit max_violation_threshold
  direction_compliance_threshold_m: 2.0  # [m] against traffic up to this -> 1
  direction_violation_threshold_m: 6.0   # [m] up to this -> 0.5, beyond -> 0
  direction_horizon_s: 1.0             # [s]
  use_speed_limit: true                # State Transformer 2's multiplicative speed-limit term
  max_overspeed_mps: 2.23              # [m/s] devkit max_overspeed_value_threshold
  progress_weight: 5.0
  ttc_weight: 5.0
  comfort_weight: 2.0
  progress_distance_threshold_m: 0.1   # [m]
  ttc_threshold_s: 0.95                # [s] devkit least_min_ttc
  ttc_stopped_speed_mps: 0.005         # [m/s]
  ttc_step_stride: 1                   # check every stride-th 0.1 s step of the TTC projection
  learned_max_lat_accel_mps2: null     # [m/s^2] learned proposals simulated above this |v * yaw rate| score 0 (null = off)
  comfort:                             # devkit ego_is_comfortable bounds
    min_lon_accel_mps2: -4.05
    max_lon_accel_mps2: 2.4
    max_abs_lat_accel_mps2: 4.89
    max_abs_jerk_mps3: 8.37
    max_abs_lon_jerk_mps3: 4.13
    max_abs_yaw_accel_radps2: 1.93
    max_abs_yaw_rate_radps: 0.95
    accel_window: 8                    # Savitzky-Golay windows (an even window is used as the odd one below)
    derivative_window: 15
    poly_order: 2
    yaw_window: 5
    yaw_accel_poly_order: 3
    history_s: 0.0                     # [s] of the driven past put before each proposal for the comfort check
                                       # (0 = PDM-Closed: the proposal alone)
