"""Command-line commands. Each module exposes ``main(words: list[str], argv: list[str]) -> int`` (words = the command) and parses its own
arguments with argparse; :mod:`edge.cli` only dispatches on the first words."""
