"""Fault injection: bad inputs, damaged logs, signals, full disks (issue 15)."""

import signal


def terminal_signals() -> None:
    """Popen's preexec_fn: SIGHUP at its default, as a process started from a terminal has
    it. A test runner started under nohup hands SIGHUP on ignored, and loctool keeps an
    ignored SIGHUP ignored (on purpose): the SIGHUP cases would test nohup instead."""
    signal.signal(signal.SIGHUP, signal.SIG_DFL)
