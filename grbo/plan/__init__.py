"""Closed-loop receding-horizon planning with Best-of-N test-time scaling (method.md, section 5)."""
