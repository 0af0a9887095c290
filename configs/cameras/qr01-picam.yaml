# QR01 downward camera: Raspberry Pi Camera (thesis section 4.1: "Raspberry Pi Camera"
# on the MIPI connector of a Raspberry Pi 4B; 720x480 is the resolution the thesis ran
# at, section 6). The thesis does not give its calibration; these numbers are a
# PLAUSIBLE NOMINAL calibration derived from the module's datasheet, not a measurement.
# Replace them with the output of ROS camera_calibration for a real flight.
#
# Assumed module: Camera Module v2 (Sony IMX219, the common Pi camera in 2021-22):
#   - active array 3280 x 2464, pixel 1.12 um, lens focal length 3.04 mm,
#     full-array field of view 62.2 x 48.8 deg (Raspberry Pi camera documentation).
#   - 720x480 output: the 2x2-binned full-FOV mode 1640x1232 scaled by the ISP to
#     720x540 (square pixels), then the centre 480 rows kept (3:2 crop).
#   - effective pixel = 1.12 um * 3280 / 720 = 5.102 um
#     fx = fy = 3.04 mm / 5.102 um = 595.8 px   (check: 2*atan(360/595.8) = 62.3 deg)
#   - principal point: the image centre in OpenCV's convention, (719/2, 479/2);
#     real modules are off by up to ~10 px (lens mounting).
#   - distortion: the v2 lens shows mild distortion at the corners; k1 = 0.15, k2 = -0.30
#     is of the order of published community calibrations of the v2 module at VGA-like
#     sizes (|k1| ~ 0.1-0.2), tangential terms 0. The largest displacement between a
#     distorted and an ideal pixel is about 6 px (two-thirds of the way to the corners),
#     2 px at the corners: mild, but enough that ignoring it costs accuracy.
image_width: 720
image_height: 480
camera_name: qr01-picam
camera_matrix:
  rows: 3
  cols: 3
  data: [595.8, 0.0, 359.5, 0.0, 595.8, 239.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.15, -0.30, 0.0, 0.0, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [595.8, 0.0, 359.5, 0.0, 0.0, 595.8, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
