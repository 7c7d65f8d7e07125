"""The emulated bridge firmware: a state machine implementing docs/protocol.md on top of the twin."""
