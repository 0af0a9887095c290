# The thesis' square test (section 4.4) with QR01 on the seed 737-tag map, as a simulated
# closed-loop flight: `tagvio experiment configs/scenarios/qr01-square.yaml --out DIR`.
# Format: DESIGN.md section 5 (paths relative to the repository root).
name: qr01-square
map: configs/maps/seed-737.yaml
vehicle: qr01
camera: {width: 720, height: 480, fx: 600, fy: 600, cx: 360, cy: 240, dist: [0, 0, 0, 0, 0],
         rate_hz: 20, exposure_s: 0.008, noise_sigma: 2.0, vignetting: 0.2, rolling_shutter_s: 0.0,
         shot_noise: 0.05, gain_jitter: 0.02, max_blur_samples: 4}
trajectory: configs/trajectories/square.yaml
estimator: iqr+fir
seed: 1
# Speed: at most 4 motion-blur sub-frames per frame, physics at the IMU rate (250 Hz).
sim: {physics_hz: 250}
# The vehicle stands where at least 3 tags are in full view (launch; then the seed's
# step setpoint to StartingPoint is the take-off); its landing gear (ground_clearance_m in
# the vehicle file) lets the camera see them on the ground.
launch: [3.45, 2.775]
