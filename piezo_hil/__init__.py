"""piezo-hil: hardware-in-the-loop control of piezoelectric nanopositioning stages."""

from __future__ import annotations

__version__ = "0.1.0"
