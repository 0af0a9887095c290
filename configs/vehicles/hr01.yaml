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

# --- simulator (services/sim): rigid body, rotors, drag (thesis eq. 1) -----------------------
# Plausible values for a 695 mm hexarotor of 3.5 kg with 13" propellers (estimates, not
# measurements of the thesis vehicle): six 150 g arm+motor+prop groups at 0.3475 m plus a
# 2.6 kg central body (~0.2 x 0.2 x 0.1 m): Jxx = Jyy ~ 0.065, Jzz ~ 0.126 kg m^2.
# Rotors: 1000 rad/s (~9.5 krpm) at full throttle, k_f = 1.26e-5 N/(rad/s)^2 -> 12.6 N per
# rotor, thrust/weight 2.2, hover at ~45 % throttle; torque/thrust 0.016 m; motor time
# constant 50 ms (large props).
dynamics:
  frame: hex_x
  arm_length_m: 0.3475           # size_m / 2
  inertia_kgm2: [0.065, 0.065, 0.126]
  thrust_coeff: 1.26e-5
  torque_coeff_m: 0.016
  motor_omega_max_rad_s: 1000.0
  motor_time_constant_s: 0.05
  drag_linear_n_s_m: [0.3, 0.3, 0.4]
  drag_quadratic_n_s2_m2: 0.05
  drag_rotational_nm_s: 3.0e-3
  # Landing gear: body origin 0.35 m above the floor when landed; the camera hangs 0.10 m
  # below the body (offset_camera_body), so it sees the mat from 0.25 m (footprint ~0.30 x
  # 0.20 m: whole tags in view). Lower, it sees no whole tag on the ground, so there is no
  # vision position, no EKF position and no offboard (PX4 and our bridge refuse it) and
  # the vehicle never takes off (see qr01.yaml).
  ground_clearance_m: 0.35
controller:
  pos_p_xy: 0.95
  pos_p_z: 1.0
  vel_max_xy: 1.5
  vel_max_up: 1.0
  vel_max_down: 0.8
  vel_p_xy: 1.8
  vel_i_xy: 0.4
  vel_d_xy: 0.2
  vel_p_z: 4.0
  vel_i_z: 2.0
  vel_d_z: 0.0
  tilt_max_deg: 30.0
  att_p: [5.0, 5.0, 2.5]
  rate_max_deg_s: [150.0, 120.0]
  rate_p: [9.0, 9.0, 4.0]
  rate_i: [5.0, 5.0, 2.0]
  rate_d: [0.15, 0.15, 0.0]
