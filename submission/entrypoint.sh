#!/usr/bin/env bash
# Serves planner=pidimt over the nuPlan devkit's submission protocol (gRPC, DetectionTracksChallenge).
# The submission image's CMD, and the same script as a plain process (docs/submission.md; the tests run it so).
#
# Environment (all optional except NUPLAN_DATA_ROOT):
#   NUPLAN_DATA_ROOT           the server reads its maps from $NUPLAN_DATA_ROOT/maps (the devkit's rule)
#   NUPLAN_MAP_VERSION         map metadata name (devkit default nuplan-maps-v1.0)
#   SUBMISSION_CONTAINER_PORT  port to serve on (devkit default 50051)
#   PIDIMT_PLANNER             pidimt (default) | pidimt_refine
#   PIDIMT_CHECKPOINT          a checkpoint file instead of the planner config's (default: the shipped one)
#   PIDIMT_MAPS_SOURCE         maps copied into $NUPLAN_DATA_ROOT/maps before serving, as the devkit's
#                              entrypoint_submission.sh does (default /mnt/data/nuplan-v1.1/maps, skipped when absent)
#   PIDIMT_OUTPUT_DIR          hydra's run folder (default /tmp/pidimt_submission)
# Arguments: further hydra overrides, e.g. planner.pidimt.device=cuda planner.pidimt.num_threads=4
#
# Exit codes: 0 after SIGTERM / SIGINT (clean shutdown), 2 when a start-up check fails (the reason is printed:
# checkpoint, device, maps, port), otherwise the devkit script's.
set -euo pipefail

planner="${PIDIMT_PLANNER:-pidimt}"
case "$planner" in
  pidimt|pidimt_refine) ;;
  *) echo "entrypoint: PIDIMT_PLANNER=$planner is not pidimt or pidimt_refine" >&2; exit 2 ;;
esac
if [ -z "${NUPLAN_DATA_ROOT:-}" ]; then
  echo "entrypoint: NUPLAN_DATA_ROOT is not set (the server reads its maps from \$NUPLAN_DATA_ROOT/maps)" >&2
  exit 2
fi

maps_source="${PIDIMT_MAPS_SOURCE:-/mnt/data/nuplan-v1.1/maps}"
if [ -d "$maps_source" ]; then
  mkdir -p "$NUPLAN_DATA_ROOT/maps"
  cp -r "$maps_source"/. "$NUPLAN_DATA_ROOT/maps/"
  echo "entrypoint: copied the maps of $maps_source into $NUPLAN_DATA_ROOT/maps"
elif [ -n "${PIDIMT_MAPS_SOURCE:-}" ]; then
  echo "entrypoint: PIDIMT_MAPS_SOURCE=$PIDIMT_MAPS_SOURCE is not a folder" >&2
  exit 2
fi

args=(planner="$planner" output_dir="${PIDIMT_OUTPUT_DIR:-/tmp/pidimt_submission}")
if [ -n "${PIDIMT_CHECKPOINT:-}" ]; then
  args+=("planner.$planner.checkpoint_path=$PIDIMT_CHECKPOINT")
fi
# exec: the server gets SIGTERM from `docker stop` itself and shuts down cleanly
exec nuplan run_submission_planner "${args[@]}" "$@"
