"""Device I/O (serial ports, u-blox, Xsens MTi, DWM1001, emulated devices). Depends on fieldnav, never the reverse."""
