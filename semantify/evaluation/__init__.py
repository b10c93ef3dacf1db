"""The evaluation stage: coverage, expressiveness, slider fidelity, the report."""
