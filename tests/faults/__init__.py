"""Fault injection: bad inputs, damaged logs, signals, full disks (issue 15)."""

import signal


def terminal_signals() -> None:
    """Popen's preexec_fn: SIGHUP and SIGINT at their defaults, as a process started from a
    terminal has them. A test runner started under nohup hands SIGHUP on ignored, one
    started as a background job of a shell without job control (``cmd &`` in a script)
    SIGINT; loctool keeps an ignored signal ignored (on purpose, as Python does for SIGINT):
    those cases would test the runner's shell instead."""
    signal.signal(signal.SIGHUP, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
