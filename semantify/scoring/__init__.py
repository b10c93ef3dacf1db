"""Scorers: ``clip`` (:mod:`semantify.scoring.clip`) and ``measure`` (:mod:`semantify.scoring.measure`)."""
