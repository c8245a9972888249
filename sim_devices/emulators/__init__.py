"""One emulator per device, each on its real wire protocol."""
