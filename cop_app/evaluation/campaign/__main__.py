"""``python -m cop_app.evaluation.campaign``: the same as ``cop-app campaign``."""

import sys

from cop_app.evaluation.campaign.cli import main

if __name__ == "__main__":
    sys.exit(main())
