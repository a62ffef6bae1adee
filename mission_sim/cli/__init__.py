"""``mission-sim``: make worlds, fly missions, annotate as an oracle, run whole campaigns.

Every command that talks to the service takes ``--url`` and bearer token(s); tokens can also
come from the environment (``MISSION_SIM_TOKEN`` and friends) to keep them out of shell
history. Exit status: 0 done, 1 the service refused or could not be reached, 2 bad input.
"""

from __future__ import annotations

# Each module adds its commands to the one app.
from mission_sim.cli import campaigns, labels, missions, worlds
from mission_sim.cli.common import app

__all__ = ["app", "campaigns", "labels", "main", "missions", "worlds"]


def main() -> None:
    """Console-script entry point (``mission-sim``)."""
    app()
