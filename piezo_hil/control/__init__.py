"""Controllers: pure objects stepped with (measurement, reference, dt)."""
