"""bayescal.readings."""
