"""Scorers: ``clip`` (:mod:`semantify.scoring.clip`) and ``measure`` (:mod:`semantify.scoring.measure`)."""

#: the scorer used when none is named (the paper's CLIP)
DEFAULT_SCORER = "clip"
