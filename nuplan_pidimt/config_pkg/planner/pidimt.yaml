# Pi-DiMT closed-loop planner: `planner=pidimt` (found through the hydra_plugins/pidimt_searchpath plugin).
# The model config (network, features, sampler defaults) and normalisation statistics travel inside the
# checkpoint: this file only points to it and sets run-time options.
pidimt:
  _target_: nuplan_pidimt.nuplan.planner.PiDiMTPlanner
  _convert_: 'all'
  checkpoint_path: null      # path of a .pt checkpoint; null -> the shipped checkpoint in checkpoints/ (package-relative)
  device: auto               # auto (CUDA when present) | cpu | cuda | cuda:<i>
  solver_steps: 10           # DPM-Solver++ steps per plan
  temperature: 0.0           # std multiplier of the initial latent (future frames); 0 = deterministic plans,
                             # better closed loop with the shipped checkpoint (README); 0.5 = Diffusion Planner
  use_phnn: null             # PHNN guidance: null -> as the checkpoint's model config (phnn.enabled); true | false
  seed: 0                    # base seed; simulation step i samples with seed + i (deterministic runs)
  mode: model                # model | refine_only
  refine: null               # refinement settings (off); see planner=pidimt_refine
  fallback_decel_mps2: 2.0   # [m/s^2] deceleration of the safe fallback trajectory
  smoothing_window: 3        # [steps] moving average of the finite-difference velocities / accelerations
  route_search_depth: 8      # [roadblock edges] route correction BFS limit (off-route start, gaps)
  num_threads: null          # torch intra-op CPU threads; null -> torch's default
  collision_guidance:         # collision constraint on the sampled plan (nuplan_pidimt.physics.collision): delay
    enabled: true             # along the plan's own path until it clears what it runs into. Fields of
                              # CollisionGuidanceConfig override its defaults (margin_m: 1.0, max_accel_mps2: 2.0,
                              # ...); null or enabled: false -> the network's plan as sampled (README "Results")
  speed_smoothing:            # jerk-penalised re-timing of the plan from the current speed and acceleration
    enabled: true             # (nuplan_pidimt.physics.speed_profile): eases braking onsets, kept only where the
                              # collision constraint finds the eased plan clear with 1 s more headway. Fields of
                              # SpeedSmoothingConfig override its defaults; null -> off (README "Results")
  carriageway: null           # lateral projection of the final plan onto the route's lanes
                              # (nuplan_pidimt.physics.carriageway): off, as chosen on val (README "The carriageway
                              # projection"); planner.pidimt.carriageway={enabled:true} turns it on, with the
                              # fields of CarriagewayConfig over its defaults
