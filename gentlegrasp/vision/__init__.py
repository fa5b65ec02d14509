"""Camera sources and preprocessing."""
