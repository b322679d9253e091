"""The I/O edge of the daemon: the only code in implementd that touches the world."""
