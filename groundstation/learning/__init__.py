"""Learners: online LSPI (Palunko section 6.2) and the load-tracking agents (chapter 6)."""
