"""grbo.sim."""
