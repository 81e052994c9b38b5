"""grbo.cli."""
