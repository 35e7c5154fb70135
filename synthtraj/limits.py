"""Documented maxima of sizes and counts, shared by the library's config dataclasses and the command lines
(a leaf module: it imports nothing of synthtraj)."""

MAX_CLUSTERS = 1000  # chain clusters C: the transition tables hold states x C counts
CLUSTERS = 80  # the default C (the paper's is 40; docs/experiments.md measures both)
MAX_BANK_SIZE = 16384  # chain walks of a run's bank: 16384 x 400 steps is ~410 MiB per process
MAX_WORKERS = 256  # processes of a local pool, DataLoader workers
MAX_THREADS = 1024  # torch CPU threads
SEED_MAX = 2**63 - 1  # numpy's SeedSequence takes any int >= 0; int64 keeps seeds portable (JSON, torch)
SEED32_MAX = 2**32 - 1  # what np.random.seed and scikit-learn's random_state accept
