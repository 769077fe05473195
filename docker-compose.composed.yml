# docker-compose.yml with the arm's side and the controller composed: one container runs the emulator and
# the controller as components of one process on one Zenoh session (`hil container`), so a command and
# the state answering it cross no process boundary; the router, the recorder and the trajectory stay
# containers of their own, and see the same keys and bytes on the bus. `hil.commands.launch.COMPOSED_COMPOSE_PLAN`
# defines these commands; tests/test_compose.py checks that they match.
#
#   docker compose -f docker-compose.composed.yml up
#   HIL_DURATION=30 docker compose -f docker-compose.composed.yml up --abort-on-container-exit
x-hil: &hil
  image: baornn-hil:0.1.0
  build: .
  init: true
  restart: unless-stopped
  stop_signal: SIGINT
  stop_grace_period: 10s
  user: "${HIL_UID:-1000}:${HIL_GID:-1000}"
  healthcheck:
    test: ["CMD-SHELL", "test $$(( $$(date +%s) - $$(stat -c %Y /tmp/hil-health) )) -le 3"]
    interval: 2s
    timeout: 2s
    retries: 3
    start_period: 30s

x-started: &started
  condition: service_healthy

services:
  router:
    <<: *hil
    command: ["router", "--listen", "tcp/0.0.0.0:7447", "--health-file", "/tmp/hil-health"]
    ports: ["127.0.0.1:7447:7447"]

  recorder:
    <<: *hil
    depends_on: {router: *started}
    volumes: ["${HIL_RUNS:-./runs}:/data"]
    command: ["recorder", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--health-file", "/tmp/hil-health",
              "--listen", "tcp/0.0.0.0:0", "--out", "/data/hil-{time}.mcap", "--summary",
              "--meta", "controller=baornn-kalman", "--meta", "profile=default", "--meta", "scenario=rectangle",
              "--meta", "seed=0"]

  arm:
    <<: *hil
    depends_on: {router: *started}
    command: ["container", "emulator+controller", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447",
              "--health-file", "/tmp/hil-health", "--listen", "tcp/0.0.0.0:0",
              "--emulator.profile", "default", "--emulator.seed", "0",
              "--controller.controller", "baornn-kalman", "--controller.seed", "0"]

  trajectory:
    <<: *hil
    restart: on-failure  # a run with HIL_DURATION ends when the trajectory does: it is not started again
    depends_on: {router: *started, arm: *started, recorder: *started}
    command: ["trajectory", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--health-file", "/tmp/hil-health",
              "--listen", "tcp/0.0.0.0:0", "--scenario", "rectangle", "--duration", "${HIL_DURATION:-0}"]
