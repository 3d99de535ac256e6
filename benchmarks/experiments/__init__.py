"""Code that the pipeline does not run, kept for the benchmarks that measure it (findings: docs/findings.md)."""
