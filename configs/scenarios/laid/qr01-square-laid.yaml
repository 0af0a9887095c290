# Not in configs/scenarios/ itself: it needs two maps made first (below), so it is no scenario a clean
# clone can fly as is (the scenario tests load every configs/scenarios/*.yaml).
# The thesis' square (qr01-square) over the seed 737-tag map as a person lays it from A3 prints:
# the camera renders runs/laid/true.yaml (map:) (every sheet shifted 2-10 mm and rotated up to 0.5 deg,
# sheet r7c13 printed 0.5 % too large), the detector and estimator use the nominal layout
# runs/laid/nominal/map.yaml (estimator_map:, lockstep only). The map to refine is best
# flown with qr01-survey-laid.yaml (a lawnmower at 1.1 m); this square is then the second flight, with
# estimator_map: the refined map. Make both maps first (configs/maps/README.md, "Refining a map"):
#   tagvio mapgen --width 4.9 --height 3.45 --sheet A3 --anchor-sheet r8c13 --out runs/laid/nominal
#   tagvio map misprint runs/laid/nominal/map.yaml runs/laid/true.yaml --seed 1 --scaled-sheet r7c13
name: qr01-square-laid
map: runs/laid/true.yaml
estimator_map: runs/laid/nominal/map.yaml
vehicle: qr01
camera: {width: 720, height: 480, fx: 600, fy: 600, cx: 360, cy: 240, dist: [0, 0, 0, 0, 0],
         rate_hz: 20, exposure_s: 0.008, noise_sigma: 2.0, vignetting: 0.2, rolling_shutter_s: 0.0,
         shot_noise: 0.05, gain_jitter: 0.02, max_blur_samples: 4}
trajectory: configs/trajectories/square.yaml
estimator: multitag
seed: 1
sim: {physics_hz: 250}
launch: [3.45, 2.775]
