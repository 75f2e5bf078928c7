"""``python -m anklebot_hil.app.doctor``."""

import sys

from anklebot_hil.app.doctor import main

sys.exit(main())
