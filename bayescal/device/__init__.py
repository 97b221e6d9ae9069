"""bayescal.device."""
