"""Benchmarks: ``python -m bench`` runs every ``bench/bench_*.py`` module's ``main()``; timings live here,
never in tests, and each is reported as a ratio against a baseline measured in the same run."""
