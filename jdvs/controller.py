"""Deprecated name of :mod:`jdvs.law` (the direct visual law, Eq. 24, and its
controllers as data), kept for user scripts. ``jdvs.controller`` *is*
``jdvs.law``: one module, two names."""

import sys

from jdvs import law

sys.modules[__name__] = law
