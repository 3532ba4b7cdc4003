"""The Table 2 harness behind ``python -m benchmarks.run``: settings, renders, searches, studies, report."""
