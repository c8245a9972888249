"""The simulated rig: one physical world and one emulator per device, on its real wire protocol."""
