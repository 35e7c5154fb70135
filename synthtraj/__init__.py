"""synthtraj: trajectory-prediction datasets from synthetic Markov-chain trajectories.

Public API (README "Your own data"): `fit_chain(tracks, ...)` fits the Markov chain on tracks held in memory,
`write_samples(out, tracks, name=...)` writes their real windows into shards, `WorldMap` is a label map in a
world frame for write_samples. Everything else is reached through the `synthtraj` command.
"""

__version__ = "0.12.0"
__all__ = ["WorldMap", "fit_chain", "write_samples"]


def __getattr__(name: str):
    """Import the API on first use, so `import synthtraj` stays light (no sklearn, cv2 or numpy)."""
    if name in ("fit_chain", "write_samples"):
        from synthtraj import datasets

        return getattr(datasets, name)
    if name == "WorldMap":
        from synthtraj.tracks import WorldMap

        return WorldMap
    raise AttributeError(f"module 'synthtraj' has no attribute {name!r}")
