"""drape."""
