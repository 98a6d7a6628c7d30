# nuPlan leaderboard submission image of nuplan_pidimt: `planner=pidimt` served by the devkit's submission planner.
#
# Build from the repository root (docs/submission.md):
#   docker build --network host -f submission/Dockerfile -t pidimt-submission:latest .
#   docker build ... --build-arg PIDIMT_PLANNER=pidimt_refine          # serve "Pi-DiMT w/ refine" instead
#
# Instead of the devkit's Dockerfile.submission (conda, torch 1.9, hydra 1.1) it installs the environment this
# project's README documents: Python 3.10, torch with CUDA, this project's wheel with its [nuplan] extra,
# nuplan-devkit v1.2.2 with --no-deps. The shipped checkpoints travel inside the wheel (package data); to bake
# in your own, copy it and point PIDIMT_CHECKPOINT at it (see the COPY example below).
ARG CUDA_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu22.04

FROM ${CUDA_IMAGE} AS base
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv python3-pip git ca-certificates libgl1 \
       libglib2.0-0 libspatialindex-dev \
    && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# --- build the project's wheel (no build tools in the final image) -----------------------------------------------
FROM base AS wheel
COPY pyproject.toml README.md /src/
COPY nuplan_pidimt /src/nuplan_pidimt
COPY hydra_plugins /src/hydra_plugins
RUN pip install "setuptools>=77" wheel && pip wheel --no-deps --no-build-isolation --wheel-dir /wheels /src

# --- the submission image -----------------------------------------------------------------------------------------
FROM base
# torch first, from the CUDA wheel index (the default index would pick another build)
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cu128
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"

# nuplan-devkit v1.2.2 (not on PyPI): its source at /nuplan_devkit, as in the devkit's own image
ARG NUPLAN_DEVKIT_REF=v1.2.2
RUN git clone --depth 1 --branch "${NUPLAN_DEVKIT_REF}" https://github.com/motional/nuplan-devkit.git /nuplan_devkit

COPY --from=wheel /wheels /wheels
RUN pip install "$(ls /wheels/nuplan_pidimt-*.whl)[nuplan]" \
    && pip install --no-deps -e /nuplan_devkit \
    && python -c "import nuplan_pidimt, nuplan.submission.submission_planner" \
    && rm -rf /wheels

# Your own checkpoint (baked in; otherwise the shipped one inside the wheel is served):
# COPY my_checkpoint.pt /opt/pidimt/checkpoint.pt
# ENV PIDIMT_CHECKPOINT=/opt/pidimt/checkpoint.pt

COPY submission/entrypoint.sh /opt/pidimt/entrypoint.sh
# the devkit's docker-compose.yml starts /nuplan_devkit/nuplan/entrypoint_submission.sh: make it this one
RUN chmod +x /opt/pidimt/entrypoint.sh \
    && ln -sf /opt/pidimt/entrypoint.sh /nuplan_devkit/nuplan/entrypoint_submission.sh

ARG PIDIMT_PLANNER=pidimt
# PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION: the devkit's challenge_pb2.py needs it with protobuf >= 4 (`nuplan`
# sets it itself; here for anything else started in the container)
ENV NUPLAN_DATA_ROOT=/data/sets/nuplan \
    NUPLAN_MAPS_ROOT=/data/sets/nuplan/maps \
    NUPLAN_EXP_ROOT=/data/exp/nuplan \
    NUPLAN_MAP_VERSION=nuplan-maps-v1.0 \
    SUBMISSION_CONTAINER_PORT=50051 \
    PIDIMT_PLANNER=${PIDIMT_PLANNER} \
    PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION=python \
    OMP_NUM_THREADS=8
RUN mkdir -p "$NUPLAN_MAPS_ROOT" "$NUPLAN_EXP_ROOT"
WORKDIR /nuplan_devkit

CMD ["/opt/pidimt/entrypoint.sh"]
