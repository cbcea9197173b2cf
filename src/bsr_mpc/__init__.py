"""bsr_mpc package."""
