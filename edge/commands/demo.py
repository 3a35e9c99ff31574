"""``kinefuse demo``: the most complete thing the system does so far.

Until the full fusion lands this runs the virtual IMU nodes over pseudo-terminals into the host
(decoded, clock-synced and summarised) through ``kinefuse nodes demo``.
"""

from __future__ import annotations

from edge.commands import nodes


def main(words: list[str], argv: list[str]) -> int:
    return nodes.main(["nodes", "demo"], argv)
