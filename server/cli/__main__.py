"""``python -m server.cli``: the ``carillon`` command."""

import sys

from server.cli.command import main

sys.exit(main())
