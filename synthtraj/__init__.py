"""synthtraj: trajectory-prediction datasets from synthetic Markov-chain trajectories.

Public API (README "Your own data"): `fit_chain(tracks, ...)` fits the Markov chain on tracks held in memory,
`write_samples(out, tracks, name=...)` writes their real windows into shards, `WorldMap` is a label map in a
world frame for write_samples. Everything else is reached through the `synthtraj` command.
"""

__version__ = "0.13.0"
__all__ = ["WorldMap", "fit_chain", "write_samples"]


# Modules moved into sub-packages (issue 40's layout): the old names `synthtraj.<module>` stay importable and
# give the module at its new place itself (not a copy), so imports, monkeypatching and isinstance agree.
MOVED = {
    "av2": "sources",
    "bank": "generator",
    "c2st": "reports",
    "chain": "generator",
    "codec": "store",
    "compare": "reports",
    "drawing": "reports",
    "engines": "generator",
    "files": "store",
    "foxglove": "reports",
    "inspection": "reports",
    "kitti": "sources",
    "mapfit": "generator",
    "maps": "generator",
    "mcap_writer": "store",
    "outdir": "store",
    "sample": "store",
    "samples": "generator",
    "shards": "store",
    "tracks": "sources",
}


class _MovedLoader:
    def __init__(self, target: str):
        self.target = target

    def create_module(self, spec):
        import importlib

        module = importlib.import_module(self.target)
        self.spec = module.__spec__
        return module

    def exec_module(self, module) -> None:
        module.__spec__ = self.spec  # the import system set the old name's spec: give the module its own back


class _MovedFinder:
    """Finds `synthtraj.<old name>`, and nothing else."""

    @staticmethod
    def find_spec(name: str, path=None, target=None):
        head, _, tail = name.rpartition(".")
        if head != "synthtraj" or tail not in MOVED:
            return None
        from importlib.util import spec_from_loader

        return spec_from_loader(name, _MovedLoader(f"synthtraj.{MOVED[tail]}.{tail}"))


def _install_finder() -> None:
    import sys

    if not any(f is _MovedFinder for f in sys.meta_path):
        sys.meta_path.insert(0, _MovedFinder)  # first: an editable install's finder would find old files


_install_finder()


def __getattr__(name: str):
    """Import the API on first use, so `import synthtraj` stays light (no sklearn, cv2 or numpy)."""
    if name in MOVED:
        import importlib

        return importlib.import_module(f"synthtraj.{MOVED[name]}.{name}")
    if name in ("fit_chain", "write_samples"):
        from synthtraj import datasets

        return getattr(datasets, name)
    if name == "WorldMap":
        from synthtraj.sources.tracks import WorldMap

        return WorldMap
    raise AttributeError(f"module 'synthtraj' has no attribute {name!r}")
