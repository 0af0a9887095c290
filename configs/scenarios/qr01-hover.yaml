# A short closed-loop flight for tests (about 16 s): take off to 0.8 m, hover, one 0.3 m
# step up at t = 4 s, hover, land. The trajectory is inline (seed trajectoryParameters keys,
# test 2 = the humble branch's hover).
name: qr01-hover
map: configs/maps/seed-737.yaml
vehicle: qr01
camera: {width: 720, height: 480, fx: 600, fy: 600, cx: 360, cy: 240, dist: [0, 0, 0, 0, 0],
         rate_hz: 20, exposure_s: 0.008, noise_sigma: 2.0, vignetting: 0.2, rolling_shutter_s: 0.0, max_blur_samples: 4}
trajectory: {test: 2, MotionStart: 5.0, Tmotion: 2.0, Trest: 3.0, StartingPoint: [2.45, 1.725, -0.8], deltaZ: 0.3}
estimator: iqr+fir
seed: 1
# Speed: at most 4 motion-blur sub-frames per frame, physics at the IMU rate (250 Hz).
sim: {physics_hz: 250}
# The vehicle stands where at least 3 tags are in full view (launch; then the seed's
# step setpoint to StartingPoint is the take-off); its landing gear (ground_clearance_m in
# the vehicle file) lets the camera see them on the ground.
launch: [2.45, 1.675]
