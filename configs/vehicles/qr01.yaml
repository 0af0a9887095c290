# QR01: the thesis' quadrotor (table 4: 0.5 kg, 250 mm). Camera extrinsics from the seed
# node config (ORIGINAL-CODE.md section 5.2): yaw_cam +90 deg, offset_camera_body
# [0, -0.105, 0] (camera 0.105 m ahead of the body origin, looking down).
name: qr01
mass_kg: 0.5
size_m: 0.250
camera:
  calibration: configs/cameras/qr01-picam.yaml
  roll_cam: 0        # deg, seed convention R_CB = Rx(roll) Ry(pitch) Rz(yaw)
  pitch_cam: 0
  yaw_cam: 90
  offset_camera_body: [0.0, -0.105, 0.0]   # body origin in camera coordinates, m
