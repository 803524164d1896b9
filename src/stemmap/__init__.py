"""stemmap — stem maps from forest laser scans."""

__version__ = "0.1.0"
