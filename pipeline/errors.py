"""The one error hierarchy of loctool; the CLI maps each class to an exit code."""

from __future__ import annotations

import errno


class LoctoolError(Exception):
    """Root of every error loctool reports to a user (one line, no traceback)."""

    exit_code = 1


class UsageError(LoctoolError):
    """The command line asks for something impossible (exit 2)."""

    exit_code = 2


class ConfigError(LoctoolError):
    """A configuration file or override is invalid (exit 2)."""

    exit_code = 2


class DataError(LoctoolError):
    """The input data cannot be used for the requested run (exit 1)."""

    exit_code = 1


class FormatError(DataError):
    """A file cannot be read: wrong format, truncated, corrupt (exit 1)."""


# errno of a failed file operation → (error class, what happened, what would fix it)
_OS_ERRORS: dict[int, tuple[type[LoctoolError], str, str]] = {
    errno.ENOSPC: (DataError, "no space left on device", "free space or choose another -o"),
    errno.EFBIG: (DataError, "file size limit reached", "raise the limit (ulimit -f), free space "
                  "or choose another -o"),
    errno.EROFS: (UsageError, "read-only file system", "choose a path on a writable disk"),
    errno.ENAMETOOLONG: (UsageError, "file name too long", "choose a shorter name"),
    errno.EACCES: (UsageError, "permission denied", "check the permissions or choose another path"),
    errno.EPERM: (UsageError, "operation not permitted", "check the permissions or choose "
                  "another path"),
    errno.ENOTDIR: (UsageError, "a part of the path is a file, not a folder", "check the path"),
    errno.EISDIR: (UsageError, "is a folder, not a file", "check the path"),
    errno.ENOENT: (UsageError, "no such file or folder", "check the path"),
    errno.EEXIST: (UsageError, "already exists", "choose another path"),
    errno.EIO: (DataError, "input/output error", "check the disk or network share"),
    errno.EMFILE: (DataError, "too many open files", "raise the limit (ulimit -n)"),
}
if hasattr(errno, "EDQUOT"):
    _OS_ERRORS[errno.EDQUOT] = (DataError, "disk quota exceeded",
                                "free space or choose another -o")
# the errors that mean "the output cannot be written here", whichever file hit them
WRITE_ERRNOS = frozenset(e for e in (errno.ENOSPC, errno.EFBIG, errno.EROFS,
                                     getattr(errno, "EDQUOT", None)) if e is not None)


def os_error(exc: OSError, writing: str | None = None) -> LoctoolError:
    """The one-line LoctoolError for an OSError: what failed, on which file, and the fix
    (WRITING names the output being written, when the failing file is only a part of it)."""
    cls, what, fix = _OS_ERRORS.get(exc.errno or 0, (
        LoctoolError, (exc.strerror or type(exc).__name__).lower(), "check the file and the disk"))
    if writing is not None:
        return cls(f"{what} writing {writing}; {fix}")
    where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
    return cls(f"{what}: {where}; {fix}" if where else f"{what}; {fix}")
