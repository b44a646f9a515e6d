"""The one exception type a user sees as a single line on the command line."""


class HrjaxError(Exception):
    """A user-facing error: bad input, a missing file, an inconsistent configuration.

    The message must say what is wrong and where (a file name, a config key). The command
    line prints it as one line and exits non-zero, without a traceback unless ``--debug``.
    """
