"""Identification: hysteresis from the outer loop (§2.4), dynamics and ARC bounds (§3.2.2, §3.4.1)."""
