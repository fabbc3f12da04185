"""``python -m piezolin``: the command-line interface."""

from piezolin.cli import main

raise SystemExit(main())
