"""drho agent: one robot's perception, local map, prediction, safe regions and B-spline QP."""
