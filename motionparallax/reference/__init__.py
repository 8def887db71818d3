"""The thesis' reference numbers (tables 3.1-3.4 and what its text states about figs. 2.11, 2.14, 3.8), in one
data file, ``thesis.yaml``, typed in from the thesis text."""

from __future__ import annotations

from importlib import resources

import yaml


def load_thesis_reference() -> dict:
    """``thesis.yaml`` as a dict: ``tables`` (``table_3_1`` ... ``table_3_4``: rows of depth, output, error_cm) and
    ``figures`` (``fig_2_11`` ...: the value the text states and how it was obtained)."""
    return yaml.safe_load(resources.files(__name__).joinpath("thesis.yaml").read_text(encoding="utf-8"))
