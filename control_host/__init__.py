"""Control host: kinematics, planner, device drivers, control loop, safety supervisor."""
