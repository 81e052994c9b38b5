"""grbo.viz."""
