"""Scorers: ``clip`` (:mod:`semantify.scoring.clip`) and ``measure`` (:mod:`semantify.scoring.measure`)."""

#: the scorer used when none is named (the paper's CLIP)
DEFAULT_SCORER = "clip"
#: what CLIP's towers compute in (``--precision``); ``auto`` chooses for the device
#: (:func:`semantify.scoring.clip.choose_precision`)
PRECISION_CHOICES = ("auto", "float32", "bfloat16", "float16")
