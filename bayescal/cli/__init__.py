"""bayescal.cli.main."""
