"""grbo.tokens."""
