"""``python -m server``: the ``carillon`` command."""

from server.cli.command import main

raise SystemExit(main())
