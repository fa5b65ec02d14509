"""Command-line tools: monitor, replay, conversions, experiments, benchmarks (python -m tools.NAME)."""
