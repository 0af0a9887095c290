# A short PX4 SITL flight for tests (tests/px4/) and for exploring PX4 parameters:
# `tagvio experiment configs/scenarios/qr01-px4-hover.yaml --autopilot px4-sitl --out DIR`.
# Take off to 0.8 m, hover, 0.3 m step up at t = 14 s, hover, land (about 20 s of flight).
# The estimator is killed (-9) at t = 10 s and not restarted: vision is lost for good, and
# PX4 (EKF2_NOAID_TOUT 1 s in configs/px4/qr01-sih.params) must declare its position invalid
# and fail safe (land) within a few seconds (tests/px4 checks it in PX4's ULog).
# Same camera, map and vehicle (its landing gear: configs/vehicles/qr01.yaml) as qr01-hover.yaml.
name: qr01-px4-hover
map: configs/maps/seed-737.yaml
vehicle: qr01
camera: {width: 720, height: 480, fx: 600, fy: 600, cx: 360, cy: 240, dist: [0, 0, 0, 0, 0],
         rate_hz: 20, exposure_s: 0.008, noise_sigma: 2.0, vignetting: 0.2, rolling_shutter_s: 0.0, max_blur_samples: 4}
trajectory: {test: 2, MotionStart: 14.0, Tmotion: 2.0, Trest: 3.0, StartingPoint: [2.45, 1.725, -0.8], deltaZ: 0.3}
estimator: multitag
seed: 1
launch: [2.45, 1.675]
faults:
  - {at_s: 10.0, kill: estimator, restart_after_s: null}
