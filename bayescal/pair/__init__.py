"""bayescal.pair."""
