"""Consensus set-up on the ground (Palunko section 7.2): the mission's graph and gains, the
consensus commands, a virtual leader, and the synchronization metrics. The law itself runs in
each vehicle process (vehicle/consensus.py)."""
