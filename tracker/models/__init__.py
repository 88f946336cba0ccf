"""Pure models, no state of a run: unicycle kinematics, target maneuvers, guidance laws,
the range/bearing sensor, wheel odometry and its uncertainty, wheel-speed control."""
