"""Geometric primitives: circle fits and rigid transforms."""
