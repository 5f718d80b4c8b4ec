"""Experiments and demos built on the twins: the spiral task and its measures."""
