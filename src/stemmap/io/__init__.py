"""Readers and writers; ``read_cloud`` picks the format from the file."""
from .clouds import read_cloud, write_cloud

__all__ = ["read_cloud", "write_cloud"]
