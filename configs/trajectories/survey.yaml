# A mapping flight over the seed 737-tag map (4.9 x 3.45 m) for `tagvio map refine`: test 3
# (tagvio's survey, not the seed's tests), a lawnmower of 5 lines along x, 0.51 m apart, at
# 1.1 m. At 1.1 m the camera footprint (720x480, f 600 px) is 1.32 x 0.88 m, so the lines
# overlap by 40 % and every view stays on the mat (line centres x 0.8-4.1, y 0.7-2.75).
# Why a survey: the square (configs/trajectories/square.yaml) sees a ring of the map, and a
# map refined from it gets the ring's scale and warp wrong; see configs/maps/README.md.
# Duration: MotionStart + 11 (Tmotion + Trest) = 169 s (peak speed 0.52 m/s on a line).
offboard_control:
  ros__parameters:
    test: 3
    MotionStart: 15.0
    Tmotion: 12.0
    Trest: 2.0
    StartingPoint: [4.1, 2.75, -1.1]
    deltaX: 3.3
    deltaY: 2.05
    survey_lines: 5
