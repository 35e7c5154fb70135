"""Real data in: KITTI, track tables, Argoverse 2 scenarios, and the dataset interface that detects a
format and converts it (the dataset interface itself, synthtraj.datasets, sits on top).
"""
