"""Command-line commands. Each module exposes ``main(words, argv) -> int`` (``words`` is the
command as typed, ``argv`` the rest) and parses its own arguments with argparse;
:mod:`edge.cli` only dispatches on the first words."""
