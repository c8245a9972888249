"""The physical world of the simulated rig: mechanism, phantom, contact, tissue disturbances."""
