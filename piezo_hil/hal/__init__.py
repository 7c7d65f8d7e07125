"""Hardware abstraction layer: the Bridge interface and its backends, opened by URL."""
