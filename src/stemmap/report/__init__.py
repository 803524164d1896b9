"""report.html and its figures (plotly is imported only when a report is written)."""
from .html import render_report, write_report

__all__ = ["render_report", "write_report"]
