"""``python -m needlect`` runs the command-line interface."""

from needlect.cli import main

raise SystemExit(main())
