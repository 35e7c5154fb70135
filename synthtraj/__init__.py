"""synthtraj: trajectory-prediction datasets from synthetic Markov-chain trajectories."""

__version__ = "0.3.0"
