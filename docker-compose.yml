# The same processes `hil up` runs, one container each, on the compose network.
# Services reach the router by its service name; recordings land in ./runs (or $HIL_RUNS), each with its
# summary (FILE.json) once the recorder stops. `hil.commands.launch.COMPOSE_PLAN` defines these commands;
# tests/test_compose.py checks that they match.
#
#   docker compose up                                          # until stopped (Ctrl-C)
#   HIL_DURATION=30 docker compose up --abort-on-container-exit  # one 30 s run of the rectangle, then down
#
# Each process rewrites /tmp/hil-health every second once it is on the bus; a container is healthy while
# that file is fresh, and a service starts only once those it depends on are healthy.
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

  emulator:
    <<: *hil
    depends_on: {router: *started}
    command: ["emulator", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--health-file", "/tmp/hil-health",
              "--listen", "tcp/0.0.0.0:0", "--profile", "default", "--seed", "0"]

  controller:
    <<: *hil
    depends_on: {router: *started, emulator: *started}
    command: ["controller", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--health-file", "/tmp/hil-health",
              "--listen", "tcp/0.0.0.0:0", "--controller", "baornn-kalman", "--seed", "0"]

  trajectory:
    <<: *hil
    restart: on-failure  # a run with HIL_DURATION ends when the trajectory does: it is not started again
    depends_on: {router: *started, controller: *started, recorder: *started}
    command: ["trajectory", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--health-file", "/tmp/hil-health",
              "--listen", "tcp/0.0.0.0:0", "--scenario", "rectangle", "--duration", "${HIL_DURATION:-0}"]
