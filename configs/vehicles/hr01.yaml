# HR01: the thesis' hexarotor (table 4: 3.5 kg, 695 mm) with a RealSense D435 colour
# camera. Seed extrinsics: yaw_cam -90 deg, offset_camera_body [0.035, 0.15, -0.1]
# (camera 0.15 m forward, 0.035 m left, 0.10 m below the body origin).
name: hr01
mass_kg: 3.5
size_m: 0.695
camera:
  calibration: configs/cameras/hr01-d435.yaml
  roll_cam: 0
  pitch_cam: 0
  yaw_cam: -90
  offset_camera_body: [0.035, 0.15, -0.1]
