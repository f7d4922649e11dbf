"""Kinematics of a hand from its compiled MuJoCo model: tree, numpy (Pinocchio), CasADi."""
