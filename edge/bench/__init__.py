"""Benchmarks: each module has ``main(words, argv)`` taking ``--json FILE`` and ``--quick``."""
