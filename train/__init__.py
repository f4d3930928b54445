"""Command-line programs: vapf-train, vapf-eval, vapf-bench."""
