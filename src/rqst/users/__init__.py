"""Simulated users that label states."""
