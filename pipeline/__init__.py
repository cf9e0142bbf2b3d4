"""Pure computation over numpy arrays: every stage's algorithm and its config."""
