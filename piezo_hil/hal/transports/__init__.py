"""Byte-stream transports to a bridge: pyserial (serial, socket://) and pyusb (bulk endpoints)."""
