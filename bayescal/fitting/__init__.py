"""bayescal.fitting.sensor."""
