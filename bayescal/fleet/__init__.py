"""bayescal.fleet.tray."""
