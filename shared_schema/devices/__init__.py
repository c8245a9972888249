"""One vocabulary per device, shared by its production driver and its emulator.

Each module here holds a device's wire facts once — object dictionaries, word layouts, packet
structs, framing and checksums — as data where the ecosystem has a format for it (the EPOS4
object dictionary is an EDS file read with ``canopen.import_od``). Driver and emulator both use
it; their independence comes from the contract tests, which check the bytes against sequences
quoted from the vendors' manuals and against clients the project did not write.
"""
