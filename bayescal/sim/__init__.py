"""bayescal.sim."""
