"""`python -m piezo_hil …` is the `piezo-hil` command."""

from __future__ import annotations

import sys

from piezo_hil.cli import main

sys.exit(main())
