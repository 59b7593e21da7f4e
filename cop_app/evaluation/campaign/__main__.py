"""``python -m cop_app.evaluation.campaign``: the same as ``cop-app campaign``."""

import sys

from cop_app.evaluation.campaign.cli import main

sys.exit(main())
