"""bsr_localization package."""
