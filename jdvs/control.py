"""Deprecated name of :mod:`jdvs.optimal` (Udwadia's optimal torque and the
weight family), a name in the published interface: ``jdvs.control.udwadia_torque``
keeps working and warns. ``jdvs.control`` *is* ``jdvs.optimal``: one module,
two names."""

import sys
import warnings

from jdvs import optimal

warnings.warn("jdvs.control is the old name of jdvs.optimal; import jdvs.optimal",
              DeprecationWarning, stacklevel=2)
sys.modules[__name__] = optimal
