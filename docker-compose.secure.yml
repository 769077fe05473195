# Mutual TLS and access control for the same services:
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up
# The `certs` service issues a CA and one certificate per identity into the `certs` volume the first time;
# every service is then a client of the router, over TLS, and may do only its part of the contract.
# A bounded run: HIL_DURATION=30, as with docker-compose.yml; the certs service's exit is not the end of the
# run, so wait for the trajectory's instead (scripts/compose-check does): `docker compose ... up -d`, then
# `docker wait "$(docker compose ... ps -q trajectory)"` and `docker compose ... stop`.
# `hil.commands.launch.SECURE_COMPOSE_PLAN` defines these commands; tests/test_compose.py checks that they match.
x-secure: &secure
  depends_on:
    certs:
      condition: service_completed_successfully

x-started: &started
  condition: service_healthy

services:
  certs:
    image: baornn-hil:0.1.0
    build: .
    restart: "no"
    user: "${HIL_UID:-1000}:${HIL_GID:-1000}"
    volumes: ["certs:/certs"]
    command: ["certs", "/certs", "--host", "router", "--host", "localhost", "--host", "127.0.0.1", "--if-missing"]

  router:
    <<: *secure
    volumes: ["certs:/certs:ro"]
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--tls", "/certs", "--ns", "hil/iiwa14", "--health-file",
              "/tmp/hil-health"]

  recorder:
    depends_on: {certs: {condition: service_completed_successfully}, router: *started}
    volumes: ["certs:/certs:ro"]
    command: ["recorder", "--ns", "hil/iiwa14", "--connect", "tls/router:7447", "--health-file", "/tmp/hil-health",
              "--mode", "client", "--tls", "/certs", "--out", "/data/hil-{time}.mcap", "--summary",
              "--meta", "controller=baornn-kalman", "--meta", "profile=default", "--meta", "scenario=rectangle",
              "--meta", "seed=0"]

  emulator:
    depends_on: {certs: {condition: service_completed_successfully}, router: *started}
    volumes: ["certs:/certs:ro"]
    command: ["emulator", "--ns", "hil/iiwa14", "--connect", "tls/router:7447", "--health-file", "/tmp/hil-health",
              "--mode", "client", "--tls", "/certs", "--profile", "default", "--seed", "0"]

  controller:
    depends_on: {certs: {condition: service_completed_successfully}, router: *started, emulator: *started}
    volumes: ["certs:/certs:ro"]
    command: ["controller", "--ns", "hil/iiwa14", "--connect", "tls/router:7447", "--health-file", "/tmp/hil-health",
              "--mode", "client", "--tls", "/certs", "--controller", "baornn-kalman", "--seed", "0"]

  trajectory:
    depends_on:
      certs: {condition: service_completed_successfully}
      router: *started
      controller: *started
      recorder: *started
    volumes: ["certs:/certs:ro"]
    command: ["trajectory", "--ns", "hil/iiwa14", "--connect", "tls/router:7447", "--health-file", "/tmp/hil-health",
              "--mode", "client", "--tls", "/certs", "--scenario", "rectangle", "--duration", "${HIL_DURATION:-0}"]

volumes:
  certs:
