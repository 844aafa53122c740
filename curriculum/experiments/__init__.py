"""Experiments over many runs (sweep, report, peer runs): they read and write run directories
and sit above the single run."""
