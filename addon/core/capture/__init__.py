"""The capture: its folder format, cameras and calibration files, and footage turned into masks and identities."""
