"""eval: batch evaluation, sweeps, ablations, figures and benchmarks; the ``cavr`` CLI."""
