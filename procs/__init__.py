"""The process shells: one thin entry point per process (python -m procs.NAME)."""
