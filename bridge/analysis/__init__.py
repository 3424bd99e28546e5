"""What a run shows: groove profiles and errors, feed-drive errors, correlations, hashes, plots.

Reads run outputs (logs and statistics); never runs anything.
"""
