"""The figures command renders PNG files from the twin."""

from __future__ import annotations

from pathlib import Path

from firmware_sim.figures import main


def test_figures_command_writes_pngs(tmp_path: Path) -> None:
    main(["--out", str(tmp_path), "--only", "3.6"])
    png = tmp_path / "fig3_6_step_first_5ms.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
