"""The emulated bridge firmware: a state machine implementing docs/protocol.md on top of the twin.

    dev = make_device(twin="p753_e501", seed=0, realtime=False)   # a ByteDevice
    reply = dev.receive(frame_bytes, time.monotonic())
"""

from __future__ import annotations

from typing import Any

from .core import BoardSpec, BridgeFirmware, DeviceError
from .device import FramedDevice
from .wrap import TwinAdapter, board_for_twin

__all__ = ["BoardSpec", "BridgeFirmware", "DeviceError", "FramedDevice", "TwinAdapter",
           "board_for_twin", "make_device"]


def make_device(twin: str = "p753_e501", seed: int = 0, realtime: bool = False,
                **board: Any) -> FramedDevice:
    """Build the emulated bridge on a twin: a ByteDevice (``receive``/``poll``/``link_lost``).

    ``twin`` names a bundled parameter file or a path; ``seed`` fixes the noise; ``realtime``
    paces the samples by the wall clock instead of lockstep virtual time. Extra keywords
    override :class:`BoardSpec` fields (``fifo_capacity``, ``max_block``, ``max_rate_hz``).
    """
    from firmware_sim.twin import load_twin_params
    params = load_twin_params(twin)
    spec = board_for_twin(params, seed, **board)
    core = BridgeFirmware(spec, lambda rate: TwinAdapter(params, rate, seed), realtime=realtime)
    return FramedDevice(core)
