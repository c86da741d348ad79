"""Classical baselines the benchmarks compare our SLAM against (optional dependencies, imported lazily)."""
