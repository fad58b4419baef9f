"""Inverse kinematics: the Panda's closed form over q7 and the damped least-squares refinement."""
