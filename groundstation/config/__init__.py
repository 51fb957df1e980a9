"""Shipped configuration: example missions (``missions/*.toml``)."""
