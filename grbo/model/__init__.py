"""grbo.model."""
