"""grbo.sampling."""
