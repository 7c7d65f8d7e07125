"""The stage state the service keeps between jobs, persisted as JSON in its state directory.

The file records the boot id of the service run that wrote it. A service that starts and
finds a file written under another boot id knows the state is stale: the bridge may have
been power-cycled and the stage moved while nobody watched, so the initialisation must be
redone (``initialised`` is cleared, the hysteresis memory dropped). The identified model and
the adapted controller estimates describe the stage, not its position, and are kept.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from piezo_hil.errors import DataError
from piezo_hil.jobs import StageState

STATE_FILE = "state.json"
TOKEN_FILE = "token"
SERVICE_FILE = "service.json"
FORMAT = 1


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def new_boot_id() -> str:
    return uuid.uuid4().hex


def ensure_private_dir(path: Path) -> Path:
    """Create the directory (0700) if needed."""
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def write_private(path: Path, text: str) -> None:
    """Write a file only its owner can read (0600), atomically."""
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, text.encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


@dataclass
class LoadedState:
    stage: StageState
    stale: bool
    previous_boot_id: str | None
    previous_written_at: str | None
    last_job: dict[str, Any] | None


class StateStore:
    """Reads and writes ``<state_dir>/state.json`` for one service run (``boot_id``)."""

    def __init__(self, state_dir: str | Path, boot_id: str) -> None:
        self.dir = ensure_private_dir(Path(state_dir))
        self.path = self.dir / STATE_FILE
        self.boot_id = boot_id

    def load(self) -> LoadedState:
        """The state left by the previous run; stale (initialisation cleared) if another boot wrote it."""
        if not self.path.exists():
            return LoadedState(StageState(stale_reason="no state yet: run init"), False, None, None, None)
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
            if not isinstance(data, dict) or data.get("format") != FORMAT:
                raise ValueError(f"format {data.get('format') if isinstance(data, dict) else '?'}, expected {FORMAT}")
            stage = StageState.from_dict(data.get("stage") or {})
        except (OSError, ValueError, TypeError) as exc:
            raise DataError(f"state file {self.path} is unreadable ({exc}); move it away to start fresh") from None
        prev_boot, prev_at = data.get("boot_id"), data.get("written_at")
        stale = prev_boot != self.boot_id
        if stale:
            stage.invalidate(f"service restarted: the state was written by boot {prev_boot} at {prev_at}; "
                             "the stage may have moved since, run init")
        return LoadedState(stage, stale, prev_boot, prev_at, data.get("last_job"))

    def save(self, stage: StageState, last_job: dict[str, Any] | None = None) -> None:
        data = {"format": FORMAT, "boot_id": self.boot_id, "written_at": utc_now(), "pid": os.getpid(),
                "stage": stage.as_dict(), "last_job": last_job}
        write_private(self.path, json.dumps(data, indent=2, default=str) + "\n")
