"""Device side of piezo-hil: the emulated bridge firmware and the physics of the bench twin.

Nothing here imports model or control code from ``piezo_hil``: the twin must be an
independent plant, so that identification and control are real tests.
"""

from __future__ import annotations
