# One image per service of the stack: targets sim, estimator, planner, wbc, recorder, and
# router (sbip router, which joins them on the compose network).
#
#   docker compose build                       # what docker-compose.yml does, or by hand:
#   docker build -f docker/Dockerfile --target wbc -t sbip-wbc .
#
# Build arguments:
#   BASE_IMAGE         a CPython 3.11 image with the venv module (default python:3.11-slim;
#                      Debian bookworm's python3 is 3.11 too: see docker/base-image.sh)
#   SBIP_PIP_NO_INDEX  1: install only from docker/wheelhouse/ (made on the host by
#                      docker/wheelhouse.sh), for builds that cannot reach a package index
#
# Each image holds one venv (/opt/sbip) with only its service's third-party
# dependencies (read from the pyproject files by docker/deps.py): sim mujoco + pin,
# planner and wbc piqp + pin, estimator pin, recorder the runtime alone; less the C++
# development files and the robot descriptions that no config names (prune-venv.py).
# The project's own packages go beside it (/opt/sbip-local, on PYTHONPATH), so a code
# change rebuilds only small last layers. The wheelhouse stays in the build stages.
ARG BASE_IMAGE=python:3.11-slim

# ---- build stages ---------------------------------------------------------------------
FROM ${BASE_IMAGE} AS build-base
ARG SBIP_PIP_NO_INDEX=0
ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_ROOT_USER_ACTION=ignore \
    SBIP_PIP_NO_INDEX=${SBIP_PIP_NO_INDEX}
WORKDIR /build

# Requirement lists of each image and the robot descriptions to keep. Only these lists
# enter the dependency layers, so an edit elsewhere in a pyproject or a robot config
# (a version, a lint setting, a parameter) leaves those layers cached.
FROM build-base AS lists
COPY docker/deps.py docker/prune-venv.py /build/docker/
COPY pyproject.toml /build/
COPY services/sim/pyproject.toml /build/services/sim/
COPY services/estimator/pyproject.toml /build/services/estimator/
COPY services/planner/pyproject.toml /build/services/planner/
COPY services/wbc/pyproject.toml /build/services/wbc/
COPY config/robots /build/config/robots
RUN mkdir -p lists \
    && for target in runtime model sim planner; do \
        python3 docker/deps.py . "$target" > "lists/$target.txt"; \
    done \
    && python3 docker/prune-venv.py robots /build/config > lists/robots.txt

FROM build-base AS build
# The wheelhouse's wheels when there are any, else only pip.sh (listed so that the
# instruction always has a source). Its build/ folder is copied where it is needed.
COPY docker/pip.sh docker/wheelhous[e]/*.whl /build/wheelhouse/
COPY docker/pip.sh docker/prune-venv.py /build/docker/
COPY --from=lists /build/lists/runtime.txt /build/lists/
RUN python3 -m venv /opt/sbip \
    && sh docker/pip.sh install -r lists/runtime.txt

FROM build AS deps-model
COPY --from=lists /build/lists/model.txt /build/lists/robots.txt /build/lists/
RUN sh docker/pip.sh install -r lists/model.txt \
    && python3 docker/prune-venv.py prune /opt/sbip lists/robots.txt

FROM deps-model AS deps-sim
COPY --from=lists /build/lists/sim.txt /build/lists/
RUN sh docker/pip.sh install -r lists/sim.txt \
    && python3 docker/prune-venv.py prune /opt/sbip lists/robots.txt

# planner and wbc declare the same dependencies (checked by tests/test_compose.py).
FROM deps-model AS deps-qp
COPY --from=lists /build/lists/planner.txt /build/lists/
RUN sh docker/pip.sh install -r lists/planner.txt \
    && python3 docker/prune-venv.py prune /opt/sbip lists/robots.txt

# The project's own packages, as wheels (config and schemas go inside sbip's).
FROM build AS local-wheels
COPY docker/pip.sh docker/wheelhous[e]/build/*.whl /build/wheelhouse/
COPY pyproject.toml /build/
COPY src /build/src
COPY config /build/config
COPY schemas /build/schemas
COPY services /build/services
RUN sh docker/pip.sh wheel --no-deps -w /build/local /build \
        /build/services/sim /build/services/estimator /build/services/planner /build/services/wbc

# Each service's own packages, outside the venv: the images add them on top of the
# (cached) dependency venv, so a code change copies a few hundred kB, not the venv.
FROM build AS build-recorder
COPY --from=local-wheels /build/local /build/local
RUN sh docker/pip.sh install --no-deps --target /opt/sbip-local /build/local/sbip-[0-9]*.whl

FROM build AS build-estimator
COPY --from=local-wheels /build/local /build/local
RUN sh docker/pip.sh install --no-deps --target /opt/sbip-local \
        /build/local/sbip-[0-9]*.whl /build/local/sbip_estimator-*.whl

FROM build AS build-planner
COPY --from=local-wheels /build/local /build/local
RUN sh docker/pip.sh install --no-deps --target /opt/sbip-local \
        /build/local/sbip-[0-9]*.whl /build/local/sbip_planner-*.whl

FROM build AS build-wbc
COPY --from=local-wheels /build/local /build/local
RUN sh docker/pip.sh install --no-deps --target /opt/sbip-local \
        /build/local/sbip-[0-9]*.whl /build/local/sbip_wbc-*.whl

FROM build AS build-sim
COPY --from=local-wheels /build/local /build/local
RUN sh docker/pip.sh install --no-deps --target /opt/sbip-local \
        /build/local/sbip-[0-9]*.whl /build/local/sbip_sim-*.whl

# ---- service images: the base image, the dependency venv, the service ----------------
FROM ${BASE_IMAGE} AS runtime
ENV PATH=/opt/sbip-local/bin:/opt/sbip/bin:${PATH} \
    PYTHONPATH=/opt/sbip-local \
    VIRTUAL_ENV=/opt/sbip \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1
# Pinocchio's wheel links the system OpenMP runtime (sbip-base:bookworm has it already).
RUN if ! ldconfig -p | grep -q 'libgomp\.so\.1'; then \
        apt-get update && apt-get install -y --no-install-recommends libgomp1 \
        && rm -rf /var/lib/apt/lists/*; \
    fi
COPY docker/healthcheck.py /usr/local/bin/sbip-healthcheck
RUN chmod 0755 /usr/local/bin/sbip-healthcheck
WORKDIR /tmp
ENTRYPOINT ["sbip"]

FROM runtime AS recorder
COPY --from=build /opt/sbip /opt/sbip
COPY --from=build-recorder /opt/sbip-local /opt/sbip-local
CMD ["service", "recorder", "--record", "/runs/run.mcap"]

# The Zenoh router the services connect to in client mode (sbip router): the runtime
# alone, so the recorder's layers exactly (no build of its own).
FROM recorder AS router
CMD ["router", "--listen", "tcp/0.0.0.0:7447"]

FROM runtime AS estimator
COPY --from=deps-model /opt/sbip /opt/sbip
COPY --from=build-estimator /opt/sbip-local /opt/sbip-local
CMD ["service", "estimator"]

FROM runtime AS planner
COPY --from=deps-qp /opt/sbip /opt/sbip
COPY --from=build-planner /opt/sbip-local /opt/sbip-local
# Compiled kernels built into the image (numba's cache beside the sources), not at start.
RUN sbip warmup
CMD ["service", "planner"]

FROM runtime AS wbc
COPY --from=deps-qp /opt/sbip /opt/sbip
COPY --from=build-wbc /opt/sbip-local /opt/sbip-local
RUN sbip warmup
CMD ["service", "wbc"]

# The "sim" slot of the stack runs the backend that config [backend] selects (the MuJoCo
# emulator by default), as the native launcher does.
FROM runtime AS sim
COPY --from=deps-sim /opt/sbip /opt/sbip
COPY --from=build-sim /opt/sbip-local /opt/sbip-local
# No OpenGL in the image: MuJoCo without a rendering backend (sbip_sim would pick EGL,
# whose missing library makes `import mujoco` fail). --render needs EGL: install libegl1
# and a Mesa driver in an image of your own and set MUJOCO_GL=egl.
ENV MUJOCO_GL=disable
RUN sbip warmup
CMD ["service", "robot"]
