"""The wire contract of sarcoscan: messages, keys, codec, errors, and the robot description."""
