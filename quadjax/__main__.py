"""``python -m quadjax``: the ``quadjax`` command (:mod:`quadjax.cli`)."""

import sys

from quadjax.cli import main

sys.exit(main())
