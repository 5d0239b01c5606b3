"""ugrt.robot: RM65 kinematics, casadi IK, drivers, the protocol simulator and safety gates."""
