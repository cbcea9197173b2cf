"""bsr_thrusters package."""
