# The same processes `hil up` starts, one container each, on the compose network.
# Services reach the router by its service name; recordings land in ./runs.
# `hil.up.COMPOSE_PLAN` defines these commands; tests/test_compose.py checks that they match.
x-hil: &hil
  image: baornn-hil:0.1.0
  build: .
  init: true
  restart: unless-stopped
  stop_signal: SIGINT
  stop_grace_period: 10s

services:
  router:
    <<: *hil
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]

  recorder:
    <<: *hil
    depends_on: [router]
    volumes: ["./runs:/data"]
    command: ["recorder", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--listen", "tcp/0.0.0.0:0",
              "--out", "/data/hil-{time}.mcap",
              "--meta", "controller=baornn-secant", "--meta", "profile=default", "--meta", "scenario=rectangle",
              "--meta", "seed=0"]

  emulator:
    <<: *hil
    depends_on: [router]
    command: ["emulator", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--listen", "tcp/0.0.0.0:0",
              "--profile", "default", "--seed", "0"]

  controller:
    <<: *hil
    depends_on: [router, emulator]
    command: ["controller", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--listen", "tcp/0.0.0.0:0",
              "--controller", "baornn-secant", "--seed", "0"]

  trajectory:
    <<: *hil
    depends_on: [router, controller, recorder]
    command: ["trajectory", "--ns", "hil/iiwa14", "--connect", "tcp/router:7447", "--listen", "tcp/0.0.0.0:0",
              "--scenario", "rectangle"]
