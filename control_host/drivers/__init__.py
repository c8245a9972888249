"""Device drivers of the control host: the same code for the real devices and their emulators."""
