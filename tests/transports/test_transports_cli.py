"""``python -m firmware_sim``: argument checks and the inspect subcommand (in process)."""

from __future__ import annotations

import pytest

from firmware_sim.__main__ import main


def test_inspect_prints_the_twin_parameters(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", "--twin", "p753_e501"]) == 0
    out = capsys.readouterr().out
    assert "p753_e501" in out
    assert "amplifier" in out and "gain" in out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["serve", "--tcp", "70000", "--echo"], "0..65535"),
        (["serve", "--pty", "--echo", "--rt-priority", "0"], "1..99"),
        (["serve", "--pty", "--paced-echo", "-5"], "> 0 Hz"),
        (["serve", "--echo"], "one of the arguments --pty --tcp is required"),
        (["serve", "--pty", "--echo", "--pin", "999"], "this machine has CPUs 0.."),
        (["serve", "--pty", "--echo", "--spin-us", "-1"], "0..100000 us"),
    ],
)
def test_bad_serve_arguments_are_refused_by_name(argv: list[str], message: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert message in capsys.readouterr().err
