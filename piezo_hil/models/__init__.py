"""Hysteresis models: the extended Dahl model of thesis chapter 2."""
