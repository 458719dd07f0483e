"""Deprecated name of :mod:`jdvs.optimal` (Udwadia's optimal torque and the
weight family), kept because user scripts call ``jdvs.control.udwadia_torque``.
``jdvs.control`` *is* ``jdvs.optimal``: one module, two names."""

import sys

from jdvs import optimal

sys.modules[__name__] = optimal
