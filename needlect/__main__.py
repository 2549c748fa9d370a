"""``python -m needlect`` runs the command-line interface."""

try:
    from needlect.app.cli import run
except KeyboardInterrupt:  # Ctrl-C before the command's own handling is in place
    import sys

    sys.stderr.write("needlect: interrupted\n")
    raise SystemExit(130) from None

run()
