"""``python -m roadpred`` runs the CLI."""

from roadpred.cli import main

main()
