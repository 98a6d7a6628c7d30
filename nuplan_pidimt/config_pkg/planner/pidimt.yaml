# Pi-DiMT closed-loop planner: `planner=pidimt` (found through the hydra_plugins/pidimt_searchpath plugin). Every
# setting is the shared run-time base (config_pkg/planner_base/pidimt.yaml, the PiDiMTPlannerConfig defaults): the
# network's plan with the collision constraint and the speed smoothing, temperature 0.
defaults:
  - /planner_base/pidimt@pidimt
  - _self_

pidimt:
  checkpoint_path: null      # the default shipped checkpoint (checkpoints/README.md)
