"""``python -m needlect`` runs the command-line interface."""

from needlect.cli import run

run()
