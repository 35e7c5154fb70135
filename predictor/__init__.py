"""predictor: the paper's multi-future trajectory predictor (PyTorch), trained on synthtraj shards."""

import sys

try:
    import torch  # noqa: F401  (every predictor module needs it)
except ImportError:
    _HINT = "the predictor needs PyTorch: pip install '.[train]' (or pip install 'synthtraj[train]')"
    if sys.argv[:1] == ["-m"]:  # python -m predictor.X: one line, exit 2, as for every bad input
        sys.stderr.write(f"error: {_HINT}\n")
        raise SystemExit(2) from None
    raise ImportError(_HINT) from None
