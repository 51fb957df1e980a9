"""Learners: online LSPI (seed section 6.2) and the load-tracking agents (chapter 6)."""
