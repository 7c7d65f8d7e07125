"""Procedures that run through the HAL on any backend: init, identify, validate, feedforward, track."""
