"""The package imports and its error types keep their phase hierarchy."""

from piezo_hil import errors


def test_errors_are_typed_by_phase() -> None:
    for cls in (errors.BridgeConnectionError, errors.ProtocolError, errors.BridgeTimeoutError,
                errors.FaultError, errors.LifecycleError):
        assert issubclass(cls, errors.BridgeError)
    fault = errors.FaultError("watchdog expired", code=3, name="WATCHDOG")
    assert (fault.code, fault.name) == (3, "WATCHDOG")
    assert issubclass(errors.ConfigError, ValueError)
