"""The robot side: KUKA LBR iiwa 7 R800 kinematics (../shared/docs/robot.md)."""
