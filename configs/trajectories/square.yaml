# The thesis' square test (T0, section 4.2 / 4.8.1) on the seed 737-tag map (4.9 x 3.45 m).
# Seed trajectoryParameters.yaml format (ROS 2 parameter file), read as the seed's is.
#
# StartingPoint: the seed's working-branch [-1, 1, -0.8] lies outside the map (its frame was
# probably the C-Square lab's mocap frame), so the 2 x 2 m square is centred on the map
# centre (2.45, 1.725). square_order "humble" (the humble/root branches: A -> -x -> -y -> +x)
# is the order of the thesis' figure 51 (Y1 is the first window), so A is the (+x, +y)
# corner: A (3.45, 2.725), B (1.45, 2.725), C (1.45, 0.725), D (3.45, 0.725). At 0.8 m the
# camera footprint (720x480, f 600 px) is 0.96 x 0.64 m, so every view stays on the mat.
# z = -0.8: the map frame is z-down (NED-like), i.e. 0.8 m above the floor.
# Duration: MotionStart + 5 (Tmotion + Trest) = 75 s.
offboard_control:
  ros__parameters:
    debug: true
    test: 0
    MotionStart: 15.0
    Tmotion: 10.0
    Trest: 2.0
    StartingPoint: [3.45, 2.725, -0.8]
    deltaX: 2.0
    deltaY: 2.0
    square_order: humble
