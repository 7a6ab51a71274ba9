"""Command-line entry points: ``amrd`` (main.py) and ``amrctl`` (amrctl.py)."""
