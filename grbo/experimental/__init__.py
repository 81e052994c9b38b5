"""grbo.experimental."""
