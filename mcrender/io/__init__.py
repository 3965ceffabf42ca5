"""Input/output: result files, plots (and, with triangle scenes, EXR images)."""
