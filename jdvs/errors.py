"""The one family of input errors.

Everything a user gives jdvs - a config file, a URDF, a resume folder, a
command-line flag, an argument of the Python API - is checked where it enters,
and a bad value raises :class:`InputError` (a ``ValueError``) with one line
that names the key or the file and says how to fix it. The CLI prints that
line and exits with status 2; any other exception is a bug in jdvs and keeps
its traceback.
"""


class InputError(ValueError):
    """A user's input is wrong: one line naming the key or the file, and the fix."""
