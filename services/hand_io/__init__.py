"""hand-IO: the robot-side gate to the hand (light: no torch, mujoco or rerun)."""
