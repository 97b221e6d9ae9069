"""bayescal.posterior.core."""
