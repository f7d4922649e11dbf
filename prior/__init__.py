"""Learned half of optigrasp: torch kinematics now; CVAE prior, point completion and the learned refinement baseline later."""
