# Pi-DiMT closed-loop planner: `planner=pidimt` (found through the hydra_plugins/pidimt_searchpath plugin). The
# shared run-time base (config_pkg/planner_base/pidimt.yaml, the PiDiMTPlannerConfig defaults: the network's plan
# with the collision constraint and the speed smoothing, temperature 0) plus the PHNN settings below.
defaults:
  - /planner_base/pidimt@pidimt
  - _self_

pidimt:
  checkpoint_path: null      # the default shipped checkpoint (checkpoints/README.md)
  phnn_rest_steps: 20        # an ego at rest (< 0.2 m/s) whose plan stays within 10 m: the PHNN refines 2 s, not
  phnn_rest_max_travel_m: 10.0  # 1 s, so the tracker does not read the plan's creep (docs/design.md; chosen on the
                             # selection split and val by a rule written first: docs/results.md)
  phnn_path_min_turn_radius_m: 5.0   # the PHNN walks forward from the ego's pose, never back along the plan's
  phnn_plan_brake_max_travel_m: 10.0 # first frames; a plan staying within 10 m bounds its force by the plan's
                             # own braking, down to 3 m/s^2 (docs/design.md; chosen as above)
