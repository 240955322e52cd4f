"""Distributed rollouts: the deterministic plan, the simulator-holding Ray actors, the driver."""
