# Pi-DiMT + PDM-style refinement ("w/ refine"): `planner=pidimt_refine`. The shared run-time base
# (config_pkg/planner_base/pidimt.yaml) with what differs below; `refine` overrides nuplan_pidimt.refine.RefineConfig
# (defaults in config/refine/default.yaml).
defaults:
  - /planner_base/pidimt@pidimt_refine
  - _self_

pidimt_refine:
  checkpoint_path: pidimt_small_synth_stage2.pt  # a bare file name = a shipped checkpoint (checkpoints/), else
                             # a path. The refinement was chosen and measured with this stage-2 network: with
                             # the stage-3 one it scores lower (docs/results.md)
  temperature: 0.5           # std multiplier of the initial latent (future frames), as measured
  mode: model_refine         # the network's plan and the rule proposals, scored; the raw plan wins when best
  refine:                    # how the best proposal is chosen (the RefineConfig defaults are PDM-Closed's):
    tie_preference: rules    # equal scores: centerline, then learned path, then the raw plan
    tie_tolerance: 0.02      # scores within 0.02 of the best count as equal (then the smallest lateral offset):
                             # stops +-1 m learned-path offsets from compounding into a drift off the road
    agent_forecast: lane_following  # moving vehicles keep their speed along their lanes: a constant-velocity
                             # forecast leaves a curve along the tangent, across the ego's lane
    scoring:
      learned_max_lat_accel_mps2: 7.0  # [m/s^2] a learned proposal simulated above this |v * yaw rate| scores 0:
                             # a learned path that hooks back is "tracked" by the kinematic bicycle, not by a car
      comfort:
        history_s: 1.0       # [s] of the driven past in the comfort check: no jerk when switching proposals
    proposals:
      centerline_lateral_offsets_m: [-1.0, 0.0, 1.0]  # [m] PDM-Closed's +-1 m centerline offsets too (State
                             # Transformer 2 has the centerline alone): the rule proposals are a superset of the
                             # refine-only baseline's, so the learned ones only add options
  collision_guidance: null   # no collision constraint on the learned plan: the refinement was measured without
  speed_smoothing: null      # no speed smoothing either (measured without; planner=pidimt has it on)
