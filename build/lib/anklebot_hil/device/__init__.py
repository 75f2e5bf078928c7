"""The device: profile (robot, sensors, users), daemon config, the DBC protocol and bus load."""
