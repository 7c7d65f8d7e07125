"""Telemetry: one publisher, MCAP and Rerun sinks, replay and reports."""
