# The stack in containers: one per service, the same commands as `sbip up` (checked by
# tests/test_compose.py), on a network of their own. A router container (`sbip router`)
# joins them: every service runs in client mode and connects to it by its service name,
# tcp/router:7447 (config [bus] mode and router, here through SBIP_BUS_MODE and
# SBIP_CONNECT). The network is internal: nothing is published on the host, no container
# has a route out, and two stacks (two project names, -p) never meet.
#
#   docker compose up --build --abort-on-container-exit   # ANYmal C trots 10 s on soft terrain
#   docker compose down                                   # runs/run.mcap is closed and readable
#
# The sim ends the run at its duration; --abort-on-container-exit (or `docker compose
# down`) then stops the controllers, then the recorder, then the router: Compose stops a
# service before those it depends on, so the recorder records the others' final status
# and the router outlives everyone it forwards for.
#
# Configuration: the config files of the native launcher (./config, mounted read-only)
# and these environment variables (or a .env file beside this one):
#   SBIP_ROBOT        robot config name (anymal_c, solo12)              default anymal_c
#   SBIP_ARGS         more `sbip up` flags, given to every service, e.g.
#                     "--terrain rigid --vx 0.2 --duration 5"
#   SBIP_RECORD       recording file name in SBIP_RUNS                   default run.mcap
#   SBIP_RUNS         host folder of the recordings                      default ./runs
#   SBIP_NAMESPACE    key prefix of this stack (as for native services)  default config [bus]
#   SBIP_USER         uid:gid the router and recorder run as             default 0:0
#   SBIP_BASE_IMAGE   base image of the build                  default python:3.11-slim
#   SBIP_PIP_NO_INDEX 1: build from docker/wheelhouse/ only (bash docker/wheelhouse.sh)
#   SBIP_TAG          tag of the built images                            default latest
# A TOML file of your own goes in ./config/ and in: SBIP_ARGS="--config /sbip/config/my.toml".
# More in docker/README.md.
#
# Security (docs/security.md): off loopback, so mutual TLS and access rules, always. The
# router, which starts first, makes this run's credentials in SBIP_RUNS/credentials (a CA,
# one key per identity, the access rules; 0600; no CA key kept) and then serves; every
# other container mounts only its own sub-folder, read-only, as SBIP_CREDENTIALS. Nothing
# secret is in an image. Each service may publish only what its manifest declares, and
# the router enforces that for every client. With a non-root SBIP_USER, create the
# folders owned by it first:
#   mkdir -p runs/credentials/{router,recorder,estimator,planner,wbc,sim} && chown -R ...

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
  # Client mode: no service listens; each connects to the router by its service name
  # (the compose network's DNS), mutual TLS because the endpoint is not loopback.
  SBIP_BUS_MODE: client
  SBIP_CONNECT: tcp/router:7447

x-service: &service
  networks: [bus]
  environment: *env
  volumes:
    - ./config:/sbip/config:ro
  restart: "no"
  stop_grace_period: 30s

# Each check is `exec`ed: on its timeout the engine kills the check itself (a shell's
# child would live on, and checks that outlive their timeout pile up under load). The
# timeout is generous because a check starts a Python process on a loaded machine.
x-healthcheck: &healthcheck
  interval: 2s
  timeout: 30s
  retries: 30

networks:
  bus:
    # No gateway, no route out, no published port: the stack talks only to itself.
    internal: true

services:
  # The Zenoh router (sbip router) every service connects to. It makes this run's
  # credentials first (the stack's flags select the namespace and the backend's
  # identity), then serves with its own identity, on the compose network only.
  router:
    <<: *service
    build:
      <<: *build
      target: router
    image: "sbip-router:${SBIP_TAG:-latest}"
    user: "${SBIP_USER:-0:0}"
    environment:
      <<: *env
      SBIP_CREDENTIALS: /stack-credentials/router
    volumes:
      - ./config:/sbip/config:ro
      - "${SBIP_RUNS:-./runs}/credentials:/stack-credentials"
    entrypoint:
      - sh
      - -c
      - >-
        sbip certs /stack-credentials --split --quiet "$$@"
        && exec sbip router --listen tcp/0.0.0.0:7447
      - sbip
    command: --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}
    healthcheck:
      <<: *healthcheck
      # A client's mutual TLS handshake with the router, as the read-only identity.
      test: >-
        SBIP_CREDENTIALS=/stack-credentials/observer
        exec sbip-healthcheck router --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}

  recorder:
    <<: *service
    build:
      <<: *build
      target: recorder
    image: "sbip-recorder:${SBIP_TAG:-latest}"
    user: "${SBIP_USER:-0:0}"
    volumes:
      - ./config:/sbip/config:ro
      - "${SBIP_RUNS:-./runs}:/runs"
      - "${SBIP_RUNS:-./runs}/credentials/recorder:/credentials:ro"
    # The other identities' keys are in SBIP_RUNS too: hidden under an empty folder.
    tmpfs: /runs/credentials
    command: >-
      service recorder --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}
      --record /runs/${SBIP_RECORD:-run.mcap} --expect estimator,planner,wbc,sim
    healthcheck:
      <<: *healthcheck
      test: "exec sbip-healthcheck recorder --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      router:
        condition: service_healthy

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
      test: "exec sbip-healthcheck estimator --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      router:
        condition: service_healthy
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
      test: "exec sbip-healthcheck planner --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      router:
        condition: service_healthy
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
      test: "exec sbip-healthcheck wbc --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      router:
        condition: service_healthy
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
      test: "exec sbip-healthcheck sim --robot ${SBIP_ROBOT:-anymal_c} ${SBIP_ARGS:-}"
    depends_on:
      router:
        condition: service_healthy
      recorder:
        condition: service_healthy
      estimator:
        condition: service_healthy
      planner:
        condition: service_healthy
      wbc:
        condition: service_healthy
