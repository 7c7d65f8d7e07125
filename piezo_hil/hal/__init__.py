"""Hardware abstraction layer: the Bridge interface and its backends, opened by URL.

    bridge = open_bridge("twin://?seed=1")
    bridge.configure(BridgeConfig(sample_rate_hz=50_000, u_min_v=-2, u_max_v=10))
    bridge.arm(); res = bridge.stream(u_v); bridge.disarm(); bridge.close()
"""

from __future__ import annotations

from piezo_hil.protocol.messages import Fault, SampleFlag

from .base import Bridge, BridgeConfig, BridgeInfo, ServoSample, StreamResult
from .registry import BACKENDS, open_bridge, register_backend

__all__ = ["Bridge", "BridgeConfig", "BridgeInfo", "ServoSample", "StreamResult", "SampleFlag", "Fault",
           "BACKENDS", "open_bridge", "register_backend"]
