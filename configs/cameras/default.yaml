# Default camera: the ideal 720x480 pinhole of the DESIGN.md scenario example
# (fx = fy = 600 px, principal point at the image centre, no distortion). Used when neither
# the service config nor the vehicle names a calibration. Not a real camera.
image_width: 720
image_height: 480
camera_name: default
camera_matrix:
  rows: 3
  cols: 3
  data: [600.0, 0.0, 360.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.0, 0.0, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [600.0, 0.0, 360.0, 0.0, 0.0, 600.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0]
