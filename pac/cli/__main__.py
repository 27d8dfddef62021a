"""``python -m pac.cli``: how the supervisor and the launcher start processes."""

import sys

from pac.cli.main import main

sys.exit(main())
