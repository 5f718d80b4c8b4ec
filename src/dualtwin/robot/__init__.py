"""Robot drivers: the RobotDriver protocol and its backends."""
