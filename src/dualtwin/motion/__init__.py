"""Motion: RMPflow, motion mapping, safety."""
