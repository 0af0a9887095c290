# The thesis' step test (section 4.7) with HR01 on the seed 737-tag map, as a simulated
# closed-loop flight: `tagvio experiment configs/scenarios/hr01-step.yaml --out DIR`.
# Format: DESIGN.md section 5 (paths relative to the repository root).
name: hr01-step
map: configs/maps/seed-737.yaml
vehicle: hr01
camera: {width: 720, height: 480, fx: 600, fy: 600, cx: 360, cy: 240, dist: [0, 0, 0, 0, 0],
         rate_hz: 20, exposure_s: 0.008, noise_sigma: 2.0, vignetting: 0.2, rolling_shutter_s: 0.0,
         shot_noise: 0.05, gain_jitter: 0.02, max_blur_samples: 4}
trajectory: configs/trajectories/step.yaml
estimator: iqr+fir
seed: 1
# Speed: at most 4 motion-blur sub-frames per frame, physics at the IMU rate (250 Hz).
sim: {physics_hz: 250}
# Ground clearance: with the seed extrinsics the camera sits 5 cm above the mat when landed
# (HR01: body 0.15 m up, camera 0.10 m below it) and sees no whole tag, so the
# EKF has no position on the ground and PX4 (and our bridge) refuse offboard. The thesis'
# vehicles armed and took off on the offboard setpoint at t = 1 s, so their cameras saw the
# mat when landed: here the legs put the camera 0.25 m above it (footprint 0.30 x 0.20 m),
# and the vehicle stands where at least 3 tags are in full view (launch; then the seed's
# step setpoint to StartingPoint is the take-off).
vehicle_overrides: {dynamics: {ground_clearance_m: 0.35}}
