"""Agents: the Policy protocol and its implementations."""
