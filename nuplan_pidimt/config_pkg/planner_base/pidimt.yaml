# Run-time settings every Pi-DiMT planner config starts from: the defaults of
# nuplan_pidimt.nuplan.planner.PiDiMTPlannerConfig (tests/nuplan_glue/test_planner_configs.py checks they are the same). A planner
# config (config_pkg/planner/<name>.yaml) places this file under its own key with the defaults entry
# `- /planner_base/pidimt@<name>` and lists only what differs. The model config (network, features) and the
# normalisation statistics travel inside the checkpoint.
_target_: nuplan_pidimt.nuplan.planner.PiDiMTPlanner
_convert_: 'all'
checkpoint_path: null       # a .pt file; null -> the default shipped checkpoint (checkpoints/, package-relative); a
                            # bare file name -> that shipped checkpoint; else a path
device: auto                # auto (CUDA when present) | cpu | cuda | cuda:<i>
solver_steps: 10            # DPM-Solver++ steps per plan
temperature: 0.0            # std multiplier of the initial latent (future frames); 0 = deterministic plans, better
                            # closed loop with the shipped checkpoints (docs/results.md); 0.5 = Diffusion Planner
use_phnn: null              # PHNN guidance: null -> as the checkpoint's model config (phnn.enabled); true | false
phnn_steps: null            # future frames the PHNN refines (S); null -> the checkpoint's (docs/design.md)
phnn_rest_steps: null       # ... from rest (speed below phnn_rest_speed_mps); null -> as phnn_steps
phnn_rest_speed_mps: 0.2    # [m/s] "at rest" for phnn_rest_steps (the devkit LQR tracker's stopping_velocity)
phnn_rest_max_travel_m: null # [m] ... only where the network's plan stays this near (null: any plan)
phnn_plan_brake_max_travel_m: null # [m] a network plan staying this near bounds the PHNN's force by the plan's
                            # own braking (null: off, the paper's PHNN; docs/design.md)
phnn_path_min_turn_radius_m: null # [m] the PHNN places its frames on the plan's path projected onto a forward
                            # curve of this radius (null: the checkpoint's phnn.path_min_turn_radius_m)
seed: 0                     # base seed; simulation step i samples with seed + i (deterministic runs)
mode: model                 # model: the network's plan | model_refine: the network's plan refined by the PDM-style
                            # rules | refine_only: the rules alone, no network
refine: null                # model_refine / refine_only: nuplan_pidimt.refine.RefineConfig fields over its defaults
                            # (config/refine/default.yaml; its mode follows `mode`); null -> the defaults
fallback_decel_mps2: 2.0    # [m/s^2] deceleration of the safe fallback trajectory
smoothing_window: 3         # [steps] moving average of the finite-difference velocities / accelerations
route_search_depth: 8       # [roadblock edges] route correction BFS limit (off-route start, gaps)
num_threads: null           # torch intra-op CPU threads; null -> torch's default
fast_path: true             # the inference fast path (false: the reference path, the same plans; docs/runtime.md)
torch_compile: false        # the fast path through torch.compile (compiles on the first steps: tens of seconds on
                            # a CPU; docs/runtime.md)
collision_guidance:         # collision constraint on the sampled plan (nuplan_pidimt.postprocess.collision): delay
  enabled: true             # along the plan's own path until it clears what it runs into. Fields of
                            # CollisionGuidanceConfig override its defaults (margin_m: 1.0, max_accel_mps2: 2.0,
                            # ...); null or enabled: false -> the network's plan as sampled (docs/results.md)
speed_smoothing:            # jerk-penalised re-timing of the plan from the current speed and acceleration
  enabled: true             # (nuplan_pidimt.postprocess.speed_profile): eases braking onsets, kept only where the
                            # collision constraint finds the eased plan clear with 1 s more headway. Fields of
                            # SpeedSmoothingConfig override its defaults; null -> off (docs/results.md)
carriageway: null           # lateral projection of the final plan onto the route's lanes
                            # (nuplan_pidimt.postprocess.carriageway): off, as chosen on val (docs/results.md);
                            # carriageway={enabled:true} turns it on, with the fields of CarriagewayConfig over its
                            # defaults
# Not listed, so that `+planner.<name>.debug_record=true` adds it: debug_record (false) keeps the network's plan,
# the neighbour predictions and the refinement proposals per step for `pidimt render`; refine_adapter (null ->
# RefineAdapterConfig's defaults) sets what the refinement reads from the map.
