# The simulated stack of `make demo` (configs/stack/sim.yaml) in containers: one tagvio image
# (Dockerfile), one container per service, plus a zenohd router (eclipse/zenoh image).
#
#   docker compose up --build --abort-on-container-exit --exit-code-from offboard
#
# ends when the offboard service has flown the square (it exits 0); the recording and the
# .rrd land in ./runs/compose/ on the host; then `tagvio demo --report-only runs/compose`
# writes the report. Every service talks to the router as a Zenoh client (tcp/zenohd:7447)
# on the compose network; the router is also published on the laptop's loopback
# (127.0.0.1:7447) so that local tools (tagvio up --profile ground, a viewer) can join.
# The simulator and px4bridge speak MAVLink over UDP between their containers, as PX4 SITL
# and a companion computer would.
name: tagvio

x-tagvio: &tagvio
  image: tagvio:latest
  build: .
  restart: on-failure
  depends_on: [zenohd]
  networks: [tagvio]
  volumes:
    - ./configs:/app/configs:ro
    - ./runs:/app/runs
  environment: &env
    TAGVIO_ZENOH_MODE: client
    TAGVIO_ZENOH_CONNECT: tcp/zenohd:7447
    TAGVIO_LOG: INFO

services:
  zenohd:
    image: eclipse/zenoh:1.10.0  # same protocol version as the eclipse-zenoh 1.10 Python wheel
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    restart: unless-stopped
    networks: [tagvio]
    ports:
      - "127.0.0.1:7447:7447"

  sim:
    <<: *tagvio
    command: ["tagvio", "run", "sim", "--vehicle", "uav0",
              "--set", "mavlink_bind=0.0.0.0:14580", "--set", "mavlink_remote=px4bridge:14540"]

  camera:
    <<: *tagvio
    command: ["tagvio", "run", "camera", "--vehicle", "uav0", "--source", "sim"]

  detector:
    <<: *tagvio
    command: ["tagvio", "run", "detector", "--vehicle", "uav0", "--set", "map=configs/maps/seed-737.yaml"]

  estimator:
    <<: *tagvio
    command: ["tagvio", "run", "estimator", "--vehicle", "uav0", "--set", "map=configs/maps/seed-737.yaml"]

  px4bridge:
    <<: *tagvio
    command: ["tagvio", "run", "px4bridge", "--vehicle", "uav0",
              "--set", "connection=udpin:0.0.0.0:14540", "--set", "offboard=true"]

  recorder:
    <<: *tagvio
    command: ["tagvio", "run", "recorder", "--vehicle", "uav0", "--out", "runs/compose/recording.mcap",
              "--exclude", "**/image"]

  viz:
    <<: *tagvio
    command: ["tagvio", "run", "viz", "--vehicle", "uav0",
              "--set", "mode=save", "--set", "rrd_path=runs/compose/viz.rrd",
              "--set", "map_path=configs/maps/seed-737.yaml"]
    stop_grace_period: 20s  # it finishes writing the .rrd on SIGTERM

  offboard:
    <<: *tagvio
    restart: "no"
    command: ["tagvio", "run", "offboard", "--vehicle", "uav0",
              "--set", "trajectory=configs/trajectories/square.yaml",
              "--set", "arm=true", "--set", "exit_when_done=true"]

networks:
  tagvio: {}
