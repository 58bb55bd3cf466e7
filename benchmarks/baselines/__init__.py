"""Baseline solvers for the hover problem: a plain NumPy iLQR and CasADi + Ipopt."""
