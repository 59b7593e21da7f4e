"""``python -m cop_app.cli``: the ``cop-app`` command line."""

import sys

from cop_app.cli import main

if __name__ == "__main__":
    sys.exit(main())
