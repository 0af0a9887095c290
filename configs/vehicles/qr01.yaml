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

# --- simulator (services/sim): rigid body, rotors, drag (thesis eq. 1) -----------------------
# Plausible values for a 250 mm racing-class quadrotor of 0.5 kg with 5" propellers; they
# are estimates, not measurements of the thesis vehicle:
# inertia: four 30 g motor+prop groups at the 0.125 m arm plus a 0.38 kg central box
# (~0.10 x 0.10 x 0.04 m): Jxx = Jyy ~ 1.4e-3, Jzz ~ 2.6e-3 kg m^2. Rotors: 2800 rad/s
# (~27 krpm) at full throttle, k_f = 5.5e-7 N/(rad/s)^2 -> 4.3 N per rotor, thrust/weight
# 3.5, hover at ~29 % throttle; torque/thrust ratio 0.012 m (5" props); motor time
# constant 20 ms.
dynamics:
  frame: quad_x
  arm_length_m: 0.125            # size_m / 2 (motor-to-motor diagonal 250 mm)
  inertia_kgm2: [1.4e-3, 1.4e-3, 2.6e-3]
  thrust_coeff: 5.5e-7           # k_f, N/(rad/s)^2
  torque_coeff_m: 0.012          # k_m, reaction torque per newton of thrust
  motor_omega_max_rad_s: 2800.0
  motor_time_constant_s: 0.02
  drag_linear_n_s_m: [0.05, 0.05, 0.08]   # body x, y, z
  drag_quadratic_n_s2_m2: 0.006           # ~0.5 rho Cd A, A ~ 0.01 m^2
  drag_rotational_nm_s: 1.0e-4
  # Landing gear: body origin 0.25 m above the floor when landed, so the downward camera
  # (at body height) sees the mat from 0.25 m (footprint ~0.30 x 0.20 m: whole tags in
  # view). Lower, it sees no whole tag on the ground, so there is no vision position, no
  # EKF position and no offboard (PX4 and our bridge refuse it) and the vehicle never
  # takes off. The thesis' vehicles armed and took off on the setpoint at t = 1 s, so their
  # cameras saw the mat when landed.
  ground_clearance_m: 0.25
# PX4-like cascade (PX4 defaults for the outer loops; SI rate gains tuned in the sim).
controller:
  pos_p_xy: 0.95
  pos_p_z: 1.0
  vel_max_xy: 2.0
  vel_max_up: 1.0
  vel_max_down: 1.0
  vel_p_xy: 1.8
  vel_i_xy: 0.4
  vel_d_xy: 0.2
  vel_p_z: 4.0
  vel_i_z: 2.0
  vel_d_z: 0.0
  tilt_max_deg: 35.0
  att_p: [6.5, 6.5, 2.8]
  rate_max_deg_s: [220.0, 200.0]
  rate_p: [18.0, 18.0, 8.0]
  rate_i: [10.0, 10.0, 4.0]
  rate_d: [0.25, 0.25, 0.0]
