"""bsr_sim package."""
