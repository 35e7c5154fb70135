"""The one exception hierarchy of synthtraj. The CLI turns each into `error: …` and exit code 2."""


class SynthtrajError(Exception):
    """Bad input or a failed operation; the message names the file or option at fault."""


class ChainError(SynthtrajError):
    """A chain file that is missing, truncated, corrupt or of an unknown version."""


class KittiError(SynthtrajError):
    """A KITTI folder that is missing, incomplete or malformed."""


class ShardError(SynthtrajError):
    """A shard file or directory that is missing, truncated, corrupt or of another schema version."""


class DataError(SynthtrajError):
    """A track table, AV2 scenario or map that is missing, unreadable or malformed (names file and
    column/row)."""


def os_error_message(e: OSError, path: object = None) -> str:
    """`PATH: reason` for an OSError (permission, disk full, file too large, is a directory ...): the file the
    error names, else `path` (the file being written when the error carries no name)."""
    name = e.filename if e.filename is not None else path
    reason = e.strerror or str(e) or type(e).__name__
    if e.filename2 is not None:
        return f"{name} -> {e.filename2}: {reason}"
    return f"{name}: {reason}" if name is not None else reason


def name_os_error(e: OSError, path: object) -> OSError:
    """`e` with `path` as its file name when it carries none (a failed write on an open file), for
    re-raising."""
    if e.filename is None:
        e.filename = str(path)
    return e
