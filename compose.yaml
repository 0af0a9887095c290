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
# The simulator and px4bridge (in the "onboard" container) speak MAVLink over UDP between
# their containers, as PX4 SITL and a companion computer would.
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
              "--set", "mavlink_bind=0.0.0.0:14580", "--set", "mavlink_remote=onboard:14540"]

  # the vehicle's own path in one container and one process (configs/stack/sim.yaml, group
  # "onboard"): camera, detector, estimator, px4bridge; the others see every key as before
  onboard:
    <<: *tagvio
    command: ["tagvio", "run", "group", "--delivery", "direct",
              "--", "camera", "--source", "sim", "--vehicle", "uav0",
              "--", "detector", "--set", "map=configs/maps/seed-737.yaml", "--vehicle", "uav0",
              "--", "estimator", "--set", "map=configs/maps/seed-737.yaml", "--vehicle", "uav0",
              "--", "px4bridge", "--set", "connection=udpin:0.0.0.0:14540", "--set", "offboard=true",
              "--vehicle", "uav0"]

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
