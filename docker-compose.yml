# The stack in containers: one per service, the same commands as `sbip up` (checked by
# tests/test_compose.py), host networking with the stack's explicit loopback endpoints
# (config [bus]: each service listens on base_port + its index and connects to the
# others; no multicast scouting).
#
#   docker compose up --build --abort-on-container-exit   # ANYmal C trots 10 s on soft terrain
#   docker compose down                                   # runs/run.mcap is closed and readable
#
# The sim ends the run at its duration; --abort-on-container-exit (or `docker compose
# down`) then stops the controllers, and the recorder last: every service depends on the
# recorder, so Compose stops it after them and it records their final status.
#
# Configuration: the config files of the native launcher (./config, mounted read-only)
# and these environment variables (or a .env file beside this one):
#   SBIP_ROBOT        robot config name (anymal_c, solo12)              default anymal_c
#   SBIP_ARGS         more `sbip up` flags, given to every service, e.g.
#                     "--terrain rigid --vx 0.2 --duration 5 --base-port 7550"
#   SBIP_RECORD       recording file name in SBIP_RUNS                   default run.mcap
#   SBIP_RUNS         host folder of the recordings                      default ./runs
#   SBIP_NAMESPACE    key prefix of this stack (as for native services)  default config [bus]
#   SBIP_USER         uid:gid the recorder writes as                     default 0:0
#   SBIP_BASE_IMAGE   base image of the build                  default python:3.11-slim
#   SBIP_PIP_NO_INDEX 1: build from docker/wheelhouse/ only (bash docker/wheelhouse.sh)
#   SBIP_TAG          tag of the built images                            default latest
# A TOML file of your own goes in ./config/ and in: SBIP_ARGS="--config /sbip/config/my.toml".
# More in docker/README.md.
#
# Security (docs/security.md): the recorder, which starts first, makes this run's
# credentials in SBIP_RUNS/credentials (a CA, one key per service, the access rules; 0600)
# before it records; every other container mounts only its own sub-folder, read-only, as
# SBIP_CREDENTIALS. The bus then talks mutual TLS, and each service may publish only what
# its manifest declares. With a non-root SBIP_USER, create the sub-folders owned by it
# first: mkdir -p runs/credentials/{recorder,estimator,planner,wbc,sim} && chown -R ...

x-build: &build
  context: .
  dockerfile: docker/Dockerfile
  network: host
  args:
    BASE_IMAGE: "${SBIP_BASE_IMAGE:-python:3.11-slim}"
    SBIP_PIP_NO_INDEX: "${SBIP_PIP_NO_INDEX:-0}"

x-env: &env
  SBIP_DATA_DIR: /sbip
  SBIP_NAMESPACE: "${SBIP_NAMESPACE:-}"
  SBIP_CREDENTIALS: /credentials

x-service: &service
  network_mode: host
  environment: *env
  volumes:
    - ./config:/sbip/config:ro
  restart: "no"
  stop_grace_period: 30s

x-healthcheck: &healthcheck
  interval: 2s
  timeout: 10s
  retries: 30

services:
  recorder:
    <<: *service
    build:
      <<: *build
      target: recorder
    image: "sbip-recorder:${SBIP_TAG:-latest}"
    user: "${SBIP_USER:-0:0}"
    environment:
      <<: *env
      SBIP_CREDENTIALS: /runs/credentials/recorder
    volumes:
      - ./config:/sbip/config:ro
      - "${SBIP_RUNS:-./runs}:/runs"
    # This run's credentials first (the stack's flags select the namespace), then the
    # recorder itself with the same command line.
    entrypoint:
      - sh
      - -c
      - 'sbip certs /runs/credentials --split --quiet "$$@" && exec sbip "$$@"'
      - sbip
    command: >-
      service recorder --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}
      --record /runs/${SBIP_RECORD:-run.mcap} --expect estimator,planner,wbc,sim
    healthcheck:
      <<: *healthcheck
      test: "sbip-healthcheck recorder --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"

  estimator:
    <<: *service
    build:
      <<: *build
      target: estimator
    image: "sbip-estimator:${SBIP_TAG:-latest}"
    volumes:
      - ./config:/sbip/config:ro
      - "${SBIP_RUNS:-./runs}/credentials/estimator:/credentials:ro"
    command: service estimator --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}
    healthcheck:
      <<: *healthcheck
      test: "sbip-healthcheck estimator --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      recorder:
        condition: service_healthy

  planner:
    <<: *service
    build:
      <<: *build
      target: planner
    image: "sbip-planner:${SBIP_TAG:-latest}"
    volumes:
      - ./config:/sbip/config:ro
      - "${SBIP_RUNS:-./runs}/credentials/planner:/credentials:ro"
    command: service planner --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}
    healthcheck:
      <<: *healthcheck
      test: "sbip-healthcheck planner --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      recorder:
        condition: service_healthy

  wbc:
    <<: *service
    build:
      <<: *build
      target: wbc
    image: "sbip-wbc:${SBIP_TAG:-latest}"
    volumes:
      - ./config:/sbip/config:ro
      - "${SBIP_RUNS:-./runs}/credentials/wbc:/credentials:ro"
    command: service wbc --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}
    healthcheck:
      <<: *healthcheck
      test: "sbip-healthcheck wbc --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      recorder:
        condition: service_healthy

  # The robot backend (config [backend]; the MuJoCo emulator by default). It waits for
  # the others' liveliness, then steps the clock until --duration and exits.
  sim:
    <<: *service
    build:
      <<: *build
      target: sim
    image: "sbip-sim:${SBIP_TAG:-latest}"
    volumes:
      - ./config:/sbip/config:ro
      - "${SBIP_RUNS:-./runs}/credentials/sim:/credentials:ro"
    command: >-
      service robot --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}
      --wait-for recorder,estimator,planner,wbc
    healthcheck:
      <<: *healthcheck
      test: "sbip-healthcheck sim --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      recorder:
        condition: service_healthy
      estimator:
        condition: service_healthy
      planner:
        condition: service_healthy
      wbc:
        condition: service_healthy
