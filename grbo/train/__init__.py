"""grbo.train."""
