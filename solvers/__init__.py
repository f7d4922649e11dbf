"""Refinement of grasps as an explicit nonlinear program (CasADi + IPOPT)."""
