"""SIGTERM on a `piezo-hil serve` process: the job stops, the stage is disarmed, the recording and
the bridge are closed, the state is saved and the token removed; exit code 0."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from piezo_hil.service.client import ServiceClient

HERE = Path(__file__).parent
ROOT = HERE.parents[1]


def test_sigterm_mid_job_shuts_down_cleanly(tmp_path: Path) -> None:
    log, state = tmp_path / "log.jsonl", tmp_path / "state"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, str(HERE / "cli_fake.py"), str(log), "serve", "--state-dir", str(state),
                             "--port", "0", "--lease-s", "30"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (state / "service.json").exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "service did not start"
            time.sleep(0.05)
        info = json.loads((state / "service.json").read_text())
        c = ServiceClient(info["url"], (state / "token").read_text().strip(), client_name="t")
        c.acquire()
        job = c.start("init", args={"steps": 1_000_000, "step_s": 0.001})
        while (c.status()["job"] or {}).get("progress", {}).get("done", 0) < 5:
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "service stopped (SIGTERM)" in err
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    order = [x.get("bridge") or (f"rec_event:{x['rec_event']}" if "rec_event" in x else None)
             or (f"rec_close:{x['rec_close']}" if "rec_close" in x else None) for x in lines]
    assert order[0] == "arm"
    i_disarm = order.index("disarm(armed=True)")
    assert order[i_disarm + 1] == "rec_event:disarmed" and order[i_disarm + 2] == "rec_close:init"
    assert order[-1] == "close"                              # the bridge is closed last
    assert 0 < lines[i_disarm + 2]["samples"] < 1_000_000
    assert not (state / "token").exists() and not (state / "service.json").exists()
    saved = json.loads((state / "state.json").read_text())
    assert saved["stage"]["initialised"] is False
    assert saved["last_job"]["job_id"] == job["job_id"] and saved["last_job"]["status"] == "stopped"
    assert "SIGTERM" in saved["last_job"]["stop_reason"]
