# Placeholder for scenario_filter=test14_hard (Test14-hard), which this package does not ship: the published file belongs to
# another project. `pidimt splits import /path/to/<its file>.yaml` registers it in the per-user registry
# ($NUPLAN_PIDIMT_CONFIG_DIR or ~/.config/nuplan_pidimt), which hydra searches before this file. Until then any
# devkit script given scenario_filter=test14_hard stops with that instruction (when it resolves its config, or at the
# latest when it builds the filter).
_target_: nuplan_pidimt.splits.split_not_imported
name: test14_hard
not_imported: ${pidimt_split_not_imported:test14_hard}
