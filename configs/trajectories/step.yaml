# The thesis' step test (T1, section 4.2 / 4.8.2) on the seed 737-tag map (4.9 x 3.45 m).
# Seed trajectoryParameters.yaml format; the thesis' own values (MotionStart 15, Tmotion 3,
# Trest 6, deltaZ 0.3: hovers at 0.8, 1.1, 1.4, 1.7 m), StartingPoint moved from the
# thesis' [2.41, 4.9] (the 4.9 x 7.1 m lab map) to the centre of the 737-tag map. At 1.7 m
# the camera footprint is 2.0 x 1.4 m, still inside the 4.9 x 3.45 m mat.
# Duration: MotionStart + 7 (Tmotion + Trest) = 78 s.
offboard_control:
  ros__parameters:
    debug: true
    test: 1
    MotionStart: 15.0
    Tmotion: 3.0
    Trest: 6.0
    StartingPoint: [2.45, 1.725, -0.8]
    deltaZ: 0.3
