"""``python -m mission_sim`` runs the ``mission-sim`` CLI."""

from mission_sim.cli import main

if __name__ == "__main__":
    main()
