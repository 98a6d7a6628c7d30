# Rule-based baseline through the same planner glue: `planner=pdm_style_refine_only` (no checkpoint, no model): the
# refinement's PDM-Closed-style proposals (centerline x IDM speeds x +-1 m offsets), simulated and scored. Output
# horizon and step follow FeatureConfig defaults (8 s at 0.1 s). The network's settings of the shared base
# (config_pkg/planner_base/pidimt.yaml) are not read.
defaults:
  - /planner_base/pidimt@pdm_style_refine_only
  - _self_

pdm_style_refine_only:
  mode: refine_only          # no network: the refinement's rule-based proposals only (RefineConfig defaults but
                             # the forecast below)
  refine:
    agent_forecast: lane_following  # as planner=pidimt_refine: moving vehicles keep their speed along their lanes
                             # (refine.agent_forecast=constant_velocity is PDM-Closed's forecast)
