"""Benchmarks of warpdrr, run from the repository root (``python -m bench.<script>``); not installed
with the package."""
