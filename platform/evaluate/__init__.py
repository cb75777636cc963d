"""Closed-loop evaluation: episodes and metrics (`episode.py`, `risk.py`, `metrics.py`) and the
Ray evaluator actors with their fault-tolerant driver (`driver.py`)."""
