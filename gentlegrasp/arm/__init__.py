"""The UR5: kinematics and motion profiles."""
