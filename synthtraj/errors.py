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
    """A track table, AV2 scenario or map that is missing, unreadable or malformed (names file and column/row)."""
