"""fullsim.mission.lazy: the background import of a command's output libraries."""

from __future__ import annotations

import sys

from fullsim.mission.lazy import prefetch_imports


def test_prefetch_imports_a_module_and_ignores_one_that_is_missing():
    name = "xml.dom.minidom"  # light, standard, not imported by the test session itself
    sys.modules.pop(name, None)
    thread = prefetch_imports(["simsim_no_such_module", name])
    thread.join(timeout=30)
    assert not thread.is_alive() and thread.daemon
    assert name in sys.modules  # imported after the missing one was skipped
