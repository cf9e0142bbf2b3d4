"""Fault injection: bad inputs, damaged logs, signals, full disks (issue 15)."""
