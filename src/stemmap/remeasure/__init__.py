"""Remeasurement of a plot across years (``stemmap remeasure``): find the same trees again in
two campaigns (:mod:`.match`), their growth and the stand's change (:mod:`.growth`), the
command's pipeline and outputs (:mod:`.run`)."""
from .campaign import Campaign, parse_date, read_campaign
from .match import Settings
from .run import Remeasurement, remeasure, run_remeasure

__all__ = ["Campaign", "Remeasurement", "Settings", "parse_date", "read_campaign", "remeasure", "run_remeasure"]
