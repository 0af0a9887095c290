# The drone's half of an offloaded deployment: camera and px4bridge on the companion computer,
# detection and estimation on the ground station (configs/stack/ground.yaml), everything through
# the router on the ground station with TLS, user/password auth and ACL.
# Prepare once: `tagvio certs certs --host ground.local --router tls/ground.local:7447` on the
# ground station, copy certs/{ca.pem,drone.pem,drone.key} and certs/zenoh/drone.json5 to the
# drone's certs/ (same paths), then run `tagvio up --profile onboard --certs certs`.
# JPEG frames keep the WiFi link small (raw mono8 720x480 at 20 Hz is 6.9 MB/s).
# Camera and px4bridge share one process and one TLS session to the router (group "drone"):
# one Python interpreter fewer on the companion computer. To detect on the drone instead,
# add detector and estimator here (and to the group) and drop them from ground.yaml.
tagvio_stack: 1
description: drone side (camera, px4bridge) of a ground-offloaded stack
vehicle: uav0
router: null                      # the router runs on the ground station
monitor: {zenoh: "${certs}/zenoh/drone.json5"}
services:
  camera:
    args: [--source, device, --set, jpeg=true]
    zenoh: "${certs}/zenoh/drone.json5"
  px4bridge:
    args: [--set, "connection=/dev/ttyACM0,921600"]
    zenoh: "${certs}/zenoh/drone.json5"
groups:
  drone: [camera, px4bridge]
