"""Plant physics of the bench twin: DAC, amplifier, hysteresis, relaxation, mechanics, sensor, ADC."""
