"""Shared domain (no Zenoh): the robot model (our URDF, FetchModel, compiled FK/Jacobian kernels), the
scenarios and the human model of eq. (1), the Table 1 pose, the cost of eq. (20) and the candidate-set type."""
