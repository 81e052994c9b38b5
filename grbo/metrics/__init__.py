"""grbo.metrics."""
