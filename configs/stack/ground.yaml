# The ground station's half of an offloaded deployment: the router (TLS, usrpwd, ACL), the
# detector and the estimator (each with its own user: the ACL lets only them publish
# detections and the pose), viz and the recorder. See onboard.yaml for the drone's half.
# No group here: detector and estimator log in as different users (the ACL lets only each
# publish its own output), and a group is one session, one user.
# Prepare once: `tagvio certs certs --host ground.local --router tls/ground.local:7447`,
# then `tagvio up --profile ground --certs certs`.
tagvio_stack: 1
description: ground side (router, detector, estimator, viz, recorder) of an offloaded stack
vehicle: uav0
router: {listen: "tls/0.0.0.0:7447", connect: "tls/localhost:7447", config: "${certs}/zenoh/router.json5"}
monitor: {zenoh: "${certs}/zenoh/ground.json5"}
services:
  detector:
    args: [--set, map=configs/maps/seed-737.yaml]   # the map printed on the floor
    zenoh: "${certs}/zenoh/detector.json5"
  estimator:
    args: [--set, map=configs/maps/seed-737.yaml]
    zenoh: "${certs}/zenoh/estimator.json5"
  recorder:
    args: [--out, "${out}/recording.mcap", --exclude, "**/image"]
    zenoh: "${certs}/zenoh/ground.json5"
  viz:
    args: [--set, mode=spawn]
    zenoh: "${certs}/zenoh/ground.json5"
