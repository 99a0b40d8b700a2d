"""``python -m egoguide.protocol.conformance --impl CMD``: see runner.main."""

from __future__ import annotations

import sys

from egoguide.protocol.conformance.runner import main

sys.exit(main())
