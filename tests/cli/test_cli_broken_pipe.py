"""`piezo-hil config | head`: a reader that closes the pipe early is not an error."""

from __future__ import annotations

import io

from piezo_hil.cli import main


class _ClosedPipe(io.StringIO):
    def write(self, s: str) -> int:
        raise BrokenPipeError(32, "Broken pipe")


def test_closed_stdout_ends_quietly_with_success() -> None:
    err = io.StringIO()
    assert main(["config"], stdout=_ClosedPipe(), stderr=err) == 0
    assert err.getvalue() == ""

