"""Offline analysis of flight logs (power spectral density of the load swing, ...)."""
