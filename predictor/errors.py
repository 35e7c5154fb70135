"""The predictor's error type: bad input that the CLIs turn into one line `error: …` and exit code 2."""

from __future__ import annotations

from synthtraj.errors import SynthtrajError


class PredictorError(SynthtrajError):
    """Bad predictor input: a checkpoint of another config, a bad option value; the message names it."""
