# qr01-hover with faults (live runs only: `tagvio experiment ... --live`): while the vehicle
# hovers at 1.1 m, kill -9 the detector and, later, px4bridge; each restarted 0.5 s later.
# The report and faults.json say what each did (apps/experiment/faults.py): its first output
# after the restart, how long poses were gone, the autopilot's error against truth around it.
# Hover at 1.1 m from 6.6 s to 15.3 s after the offboard start (Trest 8 s), so both faults
# and the 3 s after each restart fall in the hover, before the landing.
name: qr01-hover-faults
map: configs/maps/seed-737.yaml
vehicle: qr01
camera: {width: 720, height: 480, fx: 600, fy: 600, cx: 360, cy: 240, dist: [0, 0, 0, 0, 0],
         rate_hz: 20, exposure_s: 0.008, noise_sigma: 2.0, vignetting: 0.2, rolling_shutter_s: 0.0, max_blur_samples: 4}
trajectory: {test: 2, MotionStart: 5.0, Tmotion: 2.0, Trest: 8.0, StartingPoint: [2.45, 1.725, -0.8], deltaZ: 0.3}
estimator: iqr+fir
seed: 1
# px4bridge also carries the offboard setpoints: while it restarts they stop for the outage
# plus its start-up (~1 s), and PX4's default COM_OF_LOSS_T of 1 s then trips the offboard-loss
# failsafe (LAND) in about half the runs. A vehicle whose bridge may restart wants a longer
# COM_OF_LOSS_T; 2 s here.
sim: {physics_hz: 250, com_of_loss_t: 2.0}
launch: [2.45, 1.675]
faults:
  - {at_s: 7.5, kill: detector, restart_after_s: 0.5}
  - {at_s: 11.0, kill: px4bridge, restart_after_s: 0.5}
