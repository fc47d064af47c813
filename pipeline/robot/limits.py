"""What a robot session can physically be: the bounds the simulator, its options and the session
settings share (docs/method/robot.md). A light module: the command line imports it to build
its options without loading the robot's maths."""

# An exercise or a calibration lasts seconds to minutes; an hour at 100 Hz is 360 000 poses to
# solve (minutes of work). Longer is no session: 1e308 s was an OverflowError, 1e7 s a hang.
MAX_DURATION_S = 3600.0
# Split files shorter than a second hold a few messages each.
MIN_SPLIT_S = 1.0
# KUKA's Cartesian impedance controller takes 0 to 5000 N/m positional stiffness.
MAX_STIFFNESS_N_PER_M = 5000.0
# The LBR reaches 0.8 to 0.82 m and an arm in the brace adds its length: a shoulder farther than
# 2 m from the base is out of any reach.
MAX_SHOULDER_FROM_BASE_M = 2.0
# The brace holds the elbow close to the flange.
MAX_ELBOW_FROM_FLANGE_M = 0.5
# A calibration's swing, peak to peak: the sphere fit needs the elbow to move over an arc (a swing
# of 1e-300 deg is a still arm, whose centre no fit can find).
MIN_RANGE_DEG = 5.0
# The controller_manager's update rates the lbr_fri_ros2_stack runs (FRI send periods 10, 5, 2
# and 1 ms): 100 Hz is rolling's default, 200 Hz the releases', 500 Hz the demos'.
STACK_RATES_HZ = (100.0, 200.0, 500.0, 1000.0)
