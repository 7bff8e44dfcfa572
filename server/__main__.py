"""``python -m server``: the ``carillon`` command."""

from .cli import main

raise SystemExit(main())
