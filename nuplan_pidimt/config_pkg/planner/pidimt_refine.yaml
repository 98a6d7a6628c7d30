# Pi-DiMT + PDM-style refinement ("w/ refine"): `planner=pidimt_refine`. Same run-time options as
# planner=pidimt; the `refine` block overrides nuplan_pidimt.refine.RefineConfig (defaults in
# config/refine/default.yaml), plus `adapter:` (RefineAdapterConfig) if needed.
pidimt_refine:
  _target_: nuplan_pidimt.nuplan.planner.PiDiMTPlanner
  _convert_: 'all'
  checkpoint_path: pidimt_small_synth_stage2.pt  # a bare file name = a shipped checkpoint (checkpoints/), else
                             # a path. The refinement was chosen and measured with this stage-2 network: with
                             # the stage-3 one (planner=pidimt's) it scores lower (README "Results")
  device: auto               # auto (CUDA when present) | cpu | cuda | cuda:<i>
  solver_steps: 10           # DPM-Solver++ steps per plan
  temperature: 0.5           # std multiplier of the initial latent (future frames)
  use_phnn: null             # PHNN guidance: null -> as the checkpoint's model config (phnn.enabled); true | false
  seed: 0                    # base seed; simulation step i samples with seed + i (deterministic runs)
  mode: model                # model | refine_only
  refine:                    # PDM-style refinement (nuplan_pidimt.refine; defaults: config/refine/default.yaml)
    enabled: true
    mode: refine             # refine: learned plan + rule proposals, scored; the raw plan wins when best
    # how the best proposal is chosen (README "Refinement choices"; the RefineConfig defaults are PDM-Closed's):
    tie_preference: rules    # equal scores: centerline, then learned path, then the raw plan
    tie_tolerance: 0.02      # scores within 0.02 of the best count as equal (then the smallest lateral offset):
                             # stops +-1 m learned-path offsets from compounding into a drift off the road
    scoring:
      comfort:
        history_s: 1.0       # [s] of the driven past in the comfort check: no jerk when switching proposals
    proposals:
      centerline_lateral_offsets_m: [-1.0, 0.0, 1.0]  # [m] PDM-Closed's +-1 m centerline offsets too (State
                             # Transformer 2 has the centerline alone): the rule proposals are a superset of the
                             # refine-only baseline's, so the learned ones only add options
  collision_guidance: null   # no collision constraint on the learned plan: the refinement was measured without
  speed_smoothing: null      # no speed smoothing either (measured without; planner=pidimt has it on)
  carriageway: null          # no carriageway projection: the refinement scores drivable-area compliance itself
  fallback_decel_mps2: 2.0   # [m/s^2] deceleration of the safe fallback trajectory
  smoothing_window: 3        # [steps] moving average of the finite-difference velocities / accelerations
  route_search_depth: 8      # [roadblock edges] route correction BFS limit (off-route start, gaps)
  num_threads: null          # torch intra-op CPU threads; null -> torch's default
