"""Wire protocol of the bridge (docs/protocol.md): framing and message codecs."""
