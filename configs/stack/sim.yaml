# The whole simulated stack on one machine: what `make demo` (tagvio demo) and
# `docker compose up` run. Simulated vehicle + autopilot (MAVLink like PX4 SITL), synthetic
# camera, detector, estimator, px4bridge (offboard enabled: it is a simulator), the offboard
# square, recorder and viz saving an .rrd. Ends by itself when offboard finishes the trajectory.
# The vehicle's own path (camera -> detector -> estimator -> px4bridge) runs as one process,
# the group "onboard" (delivery direct: messages handed over in-process; viz and the recorder
# still see every key); `make bench` measures it against four processes (bench/README.md).
tagvio_stack: 1
description: simulated flight of the square, everything on this machine
vehicle: uav0
router: {listen: tcp/127.0.0.1:7447}
defaults: {restart: on-failure, backoff_s: 0.5, backoff_max_s: 10, stop_timeout_s: 5}
services:
  sim:
    args: [--set, mavlink_bind=127.0.0.1:14580, --set, mavlink_remote=127.0.0.1:14540]
  camera:
    args: [--source, sim]
  detector:
    args: [--set, map=configs/maps/seed-737.yaml]
  estimator:
    args: [--set, map=configs/maps/seed-737.yaml]
  px4bridge:
    args: [--set, "connection=udpin:127.0.0.1:14540", --set, offboard=true]
  recorder:
    # frames stay out of the recording (7 MB/s raw); detections, poses, odometry, truth go in
    args: [--out, "${out}/recording.mcap", --exclude, "**/image"]
  viz:
    args: [--set, mode=save, --set, "rrd_path=${out}/viz.rrd", --set, map_path=configs/maps/seed-737.yaml]
    stop_timeout_s: 20            # it finishes writing the .rrd on SIGINT
  offboard:
    args: [--set, trajectory=configs/trajectories/square.yaml, --set, arm=true, --set, exit_when_done=true]
    restart: never
groups:
  onboard: [camera, detector, estimator, px4bridge]
until: {exit: offboard}
timeout_s: 400
