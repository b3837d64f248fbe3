"""``python -m deflow_pipeline`` runs the CLI."""

from deflow_pipeline.cli import main

main()
