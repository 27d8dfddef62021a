"""Observing a running loop: live telemetry and MCAP recordings."""
