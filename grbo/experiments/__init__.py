"""End-to-end runs: ``grbo demo`` and ``grbo reproduce`` (stages, profiles, reports)."""
