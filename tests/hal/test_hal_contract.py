"""The contract every bridge backend keeps: one suite, parametrised over backends.

In-process backends always run; served backends (pty, socket, emulated USB) join when their
transports are present. Streaming and servo results must be bit-identical to ``twin://``
with the same seed: the firmware takes the same physics path whatever carries the bytes.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
import pytest

from piezo_hil.errors import FaultError, LifecycleError
from piezo_hil.hal import Bridge, BridgeConfig, open_bridge
from piezo_hil.protocol.messages import Fault, SampleFlag

SEED = 1
CFG = BridgeConfig(sample_rate_hz=20_000, u_min_v=-2.0, u_max_v=10.0, watchdog_s=2.0, safe_v=0.0,
                   safe_ramp_s=0.01, max_deadline_misses=10)

Opener = Callable[[], Bridge]


def _in_process(url: str) -> Opener:
    return lambda: open_bridge(url)


BACKENDS: dict[str, Callable[[pytest.FixtureRequest], Opener]] = {
    "twin": lambda req: _in_process(f"twin://?seed={SEED}"),
    "twin+framed": lambda req: _in_process(f"twin+framed://?seed={SEED}"),
}


@pytest.fixture(params=sorted(BACKENDS))
def opener(request: pytest.FixtureRequest) -> Opener:
    return BACKENDS[request.param](request)


def _wave(n: int = 2300) -> np.ndarray:
    t = np.arange(n) / CFG.sample_rate_hz
    u = 4.0 + 5.0 * np.sin(2 * np.pi * 40.0 * t)        # peaks at 9 V
    u[1500:1510] = 11.5                                  # beyond u_max: must be clamped
    return u


def _reference_stream(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with open_bridge(f"twin://?seed={SEED}") as ref:
        ref.configure(CFG)
        ref.arm()
        r = ref.stream(u)
        return r.adc_codes.copy(), r.flags.copy()


def _servo_run(b: Bridge, n: int = 300) -> list[tuple[int, float, float, int]]:
    s = b.servo_begin()
    out = [(s.tick, s.y_um, s.u_applied_v, s.flags)]
    u = 0.0
    for k in range(n):
        u = 2.0 + 0.02 * k - 0.1 * (s.y_um - 1.0)         # a plant-dependent answer
        s = b.servo_step(u)
        out.append((s.tick, s.y_um, s.u_applied_v, s.flags))
    b.servo_end()
    return out


def test_contract_handshake(opener: Opener) -> None:
    with opener() as b:
        i = b.info
        assert i.protocol_version == "1.0"
        assert (i.dac_bits, i.adc_bits) == (16, 16)
        assert i.u_range_v[0] <= -2.0 and i.u_range_v[1] >= 12.0
        assert i.y_range_um[0] < 0 < 11.9 < i.y_range_um[1]
        assert i.max_rate_hz >= 50_000 and i.has_truth
        assert i.model.startswith("twin-p753")
        assert b.phase == "open"


def test_contract_stream_bit_identical_to_in_process(opener: Opener) -> None:
    u = _wave()
    ref_codes, ref_flags = _reference_stream(u)
    with opener() as b:
        b.configure(CFG)
        b.arm()
        r = b.stream(u)
        assert len(r.y_um) == len(u)
        assert np.array_equal(r.adc_codes, ref_codes)
        assert np.array_equal(r.flags, ref_flags)
        assert r.true_um is not None and abs(r.true_um[-1] - r.y_um[-1]) < 0.2
        assert b.true_position_um is not None
        b.disarm()


def test_contract_servo_bit_identical_to_in_process(opener: Opener) -> None:
    with open_bridge(f"twin://?seed={SEED}") as ref:
        ref.configure(CFG)
        ref.arm()
        want = _servo_run(ref)
    with opener() as b:
        b.configure(CFG)
        b.arm()
        got = _servo_run(b)
        b.disarm()
    assert got == want
    ticks = [g[0] for g in got]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))


def test_contract_limits_clamp_and_report(opener: Opener) -> None:
    u = _wave()
    with opener() as b:
        b.configure(CFG)
        b.arm()
        r = b.stream(u)
        over = u > CFG.u_max_v
        assert np.all(r.flags[over] & SampleFlag.CLAMPED)
        assert not np.any(r.flags[~over] & SampleFlag.CLAMPED)
        b.servo_begin()
        s = b.servo_step(12.5)
        assert s.flags & SampleFlag.CLAMPED and s.u_applied_v <= CFG.u_max_v
        s = b.servo_step(-2.9)
        assert s.flags & SampleFlag.CLAMPED and s.u_applied_v >= CFG.u_min_v
        b.servo_end()
        st = b.status()
        assert st.clamped == int(over.sum()) + 2 and st.fault == Fault.NONE


def test_contract_watchdog_fault_and_recovery(opener: Opener) -> None:
    with opener() as b:
        b.configure(BridgeConfig(sample_rate_hz=20_000, watchdog_s=0.05, safe_ramp_s=0.005))
        b.arm()
        time.sleep(0.2)                       # the host goes quiet while armed
        with pytest.raises(FaultError, match="watchdog") as ei:
            b.stream(np.full(100, 1.0))
        assert ei.value.name == "WATCHDOG"
        st = b.status()
        assert st.fault == Fault.WATCHDOG and st.dac_code == b.u_to_code(0.0)
        b.clear_fault()
        b.configure(CFG)
        b.arm()
        assert len(b.stream(np.full(100, 1.0)).y_um) == 100


def test_contract_lifecycle_order(opener: Opener) -> None:
    with opener() as b:
        with pytest.raises(LifecycleError, match="configuration"):
            b.arm()
        with pytest.raises(LifecycleError):
            b.stream(np.zeros(10))
        b.configure(CFG)
        with pytest.raises(LifecycleError):
            b.servo_begin()
        b.arm()
        with pytest.raises(LifecycleError):
            b.configure(CFG)
        with pytest.raises(LifecycleError):
            b.servo_step(0.0)
        b.servo_begin()
        with pytest.raises(LifecycleError):
            b.stream(np.zeros(10))
        b.servo_end()
        b.disarm()
        b.close()
        with pytest.raises(LifecycleError):
            b.configure(CFG)


def test_contract_close_and_reopen(opener: Opener) -> None:
    b = opener()
    b.configure(CFG)
    b.arm()
    b.stream(np.full(50, 0.5))
    b.close()
    b.close()                                 # idempotent
    assert b.phase == "closed" and b.true_position_um is None
    with opener() as b2:
        assert b2.info.protocol_version == "1.0"
        b2.configure(CFG)
        b2.arm()
        r = b2.stream(np.full(50, 0.5))
        assert len(r.y_um) == 50
        b2.disarm()
