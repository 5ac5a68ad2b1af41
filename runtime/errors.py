"""User-facing errors: the CLI prints these as one line and exits non-zero."""


class DiffrenError(Exception):
    """An error caused by the user's input (file, argument, bundle); no traceback shown."""


class ClipError(DiffrenError):
    """A clip directory or one of its files is missing, corrupt or inconsistent."""


class BundleError(DiffrenError):
    """A model bundle is missing, tampered with (checksum) or of the wrong version."""


class OptionsError(DiffrenError):
    """Options that are out of range or do not go together (the CLI: a bad command line, exit 2)."""
