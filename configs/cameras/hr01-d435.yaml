# HR01 downward camera: Intel RealSense D435, colour stream (thesis section 4.1; the seed
# launch file includes realsense2_camera rs_color_launch, frame camera_color_optical_frame).
# The thesis does not give its calibration; these are NOMINAL numbers from the datasheet,
# not a measurement of that unit (each D435 stores its own factory calibration, readable
# with `rs-enumerate-devices -c`; use that or ROS camera_calibration for a real flight).
#
#   - colour sensor OmniVision OV2740, 1920x1080 native, RGB field of view 69 x 42 deg
#     (Intel RealSense D400 series datasheet, table "RGB sensor properties").
#     fx(1920) = 960 / tan(69/2 deg) = 1396 px; typical factory values are 1380-1390.
#   - 720x480 is not a native D435 colour mode; the closest with the full width is
#     848x480 (the 1920x1080 image scaled by 0.4417): fx = fy = 1385 * 0.4417 = 611.7 px.
#     The 720x480 frame is its centre crop (64 columns cut on each side), so fx, fy
#     stay and the principal point is the centre (719/2, 479/2); factory values are
#     typically within a few px of it.
#   - distortion: librealsense reports the colour stream as "Inverse Brown-Conrady" with
#     all five coefficients 0, and realsense-ros publishes camera_info with plumb_bob and
#     D = [0, 0, 0, 0, 0]; the numbers below are that.
image_width: 720
image_height: 480
camera_name: hr01-d435
camera_matrix:
  rows: 3
  cols: 3
  data: [611.7, 0.0, 359.5, 0.0, 611.7, 239.5, 0.0, 0.0, 1.0]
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
  data: [611.7, 0.0, 359.5, 0.0, 0.0, 611.7, 239.5, 0.0, 0.0, 0.0, 1.0, 0.0]
