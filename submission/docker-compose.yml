# Local test of the submission image against the devkit's own simulation image, as the devkit's
# docker-compose.yml does it (docs/submission.md). From the repository root:
#
#   export NUPLAN_DATA_ROOT=... NUPLAN_MAPS_ROOT=... NUPLAN_EXP_ROOT=... NUPLAN_DEVKIT_ROOT=/path/to/nuplan-devkit
#   docker-compose -f submission/docker-compose.yml up --build
#
# The simulation side is the devkit's entrypoint_simulation.sh unchanged: one scenario of the nuPlan mini split
# (log 2021.07.16.20.45.29_veh-35_01095_01486 under $NUPLAN_DATA_ROOT/nuplan-v1.1/splits/mini) through
# planner=remote_planner; its results land in $NUPLAN_EXP_ROOT.
version: "3.7"

services:
  submission:
    image: ${SUBMISSION_IMAGE:-pidimt-submission:latest}
    build:
      context: ..
      dockerfile: submission/Dockerfile
    volumes:
      - "$NUPLAN_MAPS_ROOT:/data/sets/nuplan/maps:rw"
    environment:
      SUBMISSION_CONTAINER_PORT: "${SUBMISSION_CONTAINER_PORT:-50051}"
    network_mode: "host"
    tty: true
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: ["gpu"]

  simulation:
    image: ${SIMULATION_IMAGE:-nuplan/nuplan}
    build:
      context: ${NUPLAN_DEVKIT_ROOT:?set NUPLAN_DEVKIT_ROOT to your nuplan-devkit checkout}
      dockerfile: Dockerfile
    volumes:
      - "$NUPLAN_DATA_ROOT:/data/sets/nuplan:rw"
      - "$NUPLAN_EXP_ROOT:/data/exp/nuplan:rw"
    environment:     # the devkit's .env, and what its entrypoint_simulation.sh reads
      NUPLAN_DATA_STORE: "local"
      NUPLAN_TEST_MAPS_VERSION: "nuplan-maps-v1.0"
      SUBMISSION_CONTAINER_PORT: "${SUBMISSION_CONTAINER_PORT:-50051}"
      CONTESTANT_ID: "test"
      SUBMISSION_ID: "contestant"
      SCENARIO_FILTER_ID: ""
      NUPLAN_CHALLENGE: "${NUPLAN_CHALLENGE:-closed_loop_nonreactive_agents}"
      NUPLAN_PLANNER: "[remote_planner]"
    network_mode: "host"
    depends_on:
      - submission
    entrypoint: /nuplan_devkit/nuplan/entrypoint_simulation.sh
