# Mutual TLS and access control for the same services:
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up
# The `certs` service issues a CA and one certificate per identity into the `certs` volume the first time;
# every service is then a client of the router, over TLS, and may do only its part of the contract.
# `hil.up.SECURE_COMPOSE_PLAN` defines these commands; tests/test_compose.py checks that they match.
x-secure: &secure
  depends_on:
    certs:
      condition: service_completed_successfully

services:
  certs:
    image: baornn-hil:0.1.0
    build: .
    restart: "no"
    volumes: ["certs:/certs"]
    command: ["certs", "/certs", "--host", "router", "--host", "localhost", "--host", "127.0.0.1", "--if-missing"]

  router:
    <<: *secure
    volumes: ["certs:/certs:ro"]
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--tls", "/certs", "--ns", "hil/iiwa14"]

  recorder:
    <<: *secure
    volumes: ["certs:/certs:ro"]
    command: ["recorder", "--ns", "hil/iiwa14", "--connect", "tls/router:7447", "--mode", "client", "--tls",
              "/certs", "--out", "/data/hil-{time}.mcap", "--meta", "controller=baornn-secant", "--meta",
              "profile=default", "--meta", "scenario=rectangle", "--meta", "seed=0"]

  emulator:
    <<: *secure
    volumes: ["certs:/certs:ro"]
    command: ["emulator", "--ns", "hil/iiwa14", "--connect", "tls/router:7447", "--mode", "client", "--tls",
              "/certs", "--profile", "default", "--seed", "0"]

  controller:
    <<: *secure
    volumes: ["certs:/certs:ro"]
    command: ["controller", "--ns", "hil/iiwa14", "--connect", "tls/router:7447", "--mode", "client", "--tls",
              "/certs", "--controller", "baornn-secant", "--seed", "0"]

  trajectory:
    <<: *secure
    volumes: ["certs:/certs:ro"]
    command: ["trajectory", "--ns", "hil/iiwa14", "--connect", "tls/router:7447", "--mode", "client", "--tls",
              "/certs", "--scenario", "rectangle"]

volumes:
  certs:
