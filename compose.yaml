# The EgoSteer stack. This file is the one stack definition: `docker compose up` runs it in
# containers, and `egosteer up` runs the same services as local processes (services/launcher.py
# reads this file and only rewrites the bus endpoints to loopback).
#
#   docker compose up                                  # full simulated stack
#   docker compose up --scale curation-worker=4        # more curation workers
#   docker compose --profile gpu up trainer            # GPU trainer (needs the NVIDIA runtime)
#
# A machine too slow for the stack in real time (2 CPU cores, no GPU) can slow the simulator and
# put the control loops on simulated time, so every deadline holds in simulated seconds:
#   EGOSTEER_SIM_RTF=0.5 EGOSTEER_CLOCK=sim docker compose up     (`egosteer demo` picks its own)
#
# x-egosteer (ignored by docker): local=false keeps a service out of `egosteer up` unless named
# with --only; ready=alive makes the launcher wait for the service's liveliness token.
name: egosteer

x-image: &image
  image: egosteer:latest
  build:
    context: .
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  init: true
  stop_grace_period: 10s
  ipc: "service:router"   # one IPC namespace so frames travel through shared memory

x-bus-env: &bus-env
  EGOSTEER_ZENOH_CONNECT: tcp/router:7447
  EGOSTEER_ROBOT_ID: sim0
  EGOSTEER_LOG: INFO

x-gpu: &gpu
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

x-health: &health
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 30s

services:
  router:
    <<: *image
    ipc: shareable
    command: ["egosteer", "router"]
    environment:
      EGOSTEER_ZENOH_MODE: router
      EGOSTEER_ZENOH_LISTEN: tcp/0.0.0.0:7447
      EGOSTEER_ROBOT_ID: sim0
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
    x-egosteer:
      ready: port

  monitor:
    <<: *image
    command: ["egosteer", "run", "monitor"]
    environment:
      <<: *bus-env
    depends_on: [router]
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "monitor"]
    x-egosteer:
      ready: alive

  simulator:
    <<: *image
    command: ["egosteer", "run", "simulator", "--set", "task=pick_up_object", "--set", "width=128", "--set", "height=96",
              "--set", "rtf=${EGOSTEER_SIM_RTF:-1.0}"]
    environment:
      <<: *bus-env
      MUJOCO_GL: egl
      PYOPENGL_PLATFORM: egl
    depends_on: [router]
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "simulator"]
    x-egosteer:
      ready: alive

  # The unified robot stack: IK controller (100 Hz arms, 80 Hz hands), glove bridge (a device
  # adapter on UDP; `egosteer teleop collect --bus` runs the scripted operator instead), the
  # intervention arbiter (teleop / policy / intervention, RTC chunk execution) and the recorder.
  controller:
    <<: *image
    command: ["egosteer", "run", "controller", "--set", "clock=${EGOSTEER_CLOCK:-wall}"]
    environment:
      <<: *bus-env
    # the 100 Hz loop asks for SCHED_FIFO (shared/realtime.py); without the capability it falls
    # back to normal scheduling and says so in its status
    cap_add: [SYS_NICE]
    ulimits:
      rtprio: 99
    depends_on: [router, simulator]
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "controller"]
    x-egosteer:
      ready: alive

  teleop:
    <<: *image
    command: ["egosteer", "run", "teleop", "--set", "source=udp", "--set", "port=9870"]
    environment:
      <<: *bus-env
    depends_on: [router]
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "teleop"]
    x-egosteer:
      ready: alive

  arbiter:
    <<: *image
    command: ["egosteer", "run", "arbiter", "--set", "mode=teleop", "--set", "blend_steps=12",
              "--set", "clock=${EGOSTEER_CLOCK:-wall}"]
    environment:
      <<: *bus-env
    depends_on: [router, controller]
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "arbiter"]
    x-egosteer:
      ready: alive

  recorder:
    <<: *image
    command: ["egosteer", "run", "recorder", "--set", "out_dir=/data/robot"]
    environment:
      <<: *bus-env
    volumes:
      - ./data:/data
    depends_on: [router]
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "recorder"]
    x-egosteer:
      ready: alive

  # EgoSmith curation: the job API (HTTP on 8088, leases over Zenoh) and horizontally scaled workers.
  #   curl -H "Authorization: Bearer $EGOSTEER_CURATION_TOKENS" -X POST localhost:8088/v1/jobs \
  #        -d '{"sources": ["egodex"], "dataset": "egodex", "quality": 8}'
  curation-api:
    <<: *image
    command: ["egosteer", "run", "curation-api", "--set", "roots=/data/raw", "--set", "out_root=/data/curated",
              "--set", "db=sqlite:////data/curation-jobs.db", "--set", "host=${EGOSTEER_HTTP_HOST:-0.0.0.0}",
              "--set", "port=8088"]
    environment:
      <<: *bus-env
      EGOSTEER_CURATION_TOKENS: ${EGOSTEER_CURATION_TOKENS:-change-me}
    volumes:
      - ./data:/data
    ports:
      - "127.0.0.1:8088:8088"
    depends_on: [router]
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "curation-api"]
    x-egosteer:
      ready: alive

  curation-worker:
    <<: *image
    command: ["egosteer", "run", "curation-worker"]
    environment:
      <<: *bus-env
    volumes:
      - ./data:/data
    depends_on: [router, curation-api]
    deploy:
      replicas: 1
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "curation-worker"]
    x-egosteer:
      ready: alive
      ready_timeout_s: 120

  # Puts the trained checkpoint the stack serves in place, if it is not there yet (an init step):
  # copies the committed models/egosteer-tiny-sim, or, without it, builds it with the recipe that
  # produced it (scripted demonstrations + post-training; see models/README.md).
  checkpoint:
    <<: *image
    restart: "no"
    command: ["egosteer", "policy", "ensure", "--out", "/checkpoints/egosteer-tiny-sim", "--from", "models/egosteer-tiny-sim"]
    volumes:
      - ./checkpoints:/checkpoints
    x-egosteer:
      oneshot: true
      ready_timeout_s: 3600

  policy:
    <<: [*image, *gpu]
    image: egosteer-gpu:latest
    build:
      context: .
      dockerfile: docker/Dockerfile.gpu
    command: ["egosteer", "run", "policy", "--set", "checkpoint=/checkpoints/egosteer-tiny-sim", "--set", "device=auto"]
    environment:
      <<: *bus-env
    volumes:
      - ./checkpoints:/checkpoints:ro
    depends_on:
      router:
        condition: service_started
      checkpoint:
        condition: service_completed_successfully
    healthcheck:
      <<: *health
      test: ["CMD", "egosteer", "ping", "policy"]
    x-egosteer:
      ready: alive
      ready_timeout_s: 120
