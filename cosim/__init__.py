"""Co-simulation master: plant FMU + 1 kHz FRI joint-impedance controller + ball flight."""
