"""The robot side: KUKA LBR iiwa 7 R800 kinematics (docs/method/robot.md)."""
