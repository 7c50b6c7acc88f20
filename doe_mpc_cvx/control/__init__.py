"""Layer 4, control: the DOE MPC (its criteria, the QP and its solvers), the online session and the closed loop."""
