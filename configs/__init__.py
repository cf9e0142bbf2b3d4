"""Stage default configs and the robot profile (package data)."""
