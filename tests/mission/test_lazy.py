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


def test_prefetched_imports_joins_the_thread_when_the_block_raises(tmp_path, monkeypatch):
    """A block that fails (an input error) leaves no import running behind it: the process
    must not reach interpreter shutdown with the thread inside an extension module's set-up
    (that aborted ``simsim gridfit`` with status −6 instead of its error's 2)."""
    import pytest

    from fullsim.mission.lazy import prefetched_imports

    (tmp_path / "simsim_slow_import.py").write_text("import time\ntime.sleep(0.5)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("simsim_slow_import", None)
    with pytest.raises(ValueError, match="bad input"):
        with prefetched_imports(["simsim_slow_import"]) as thread:
            raise ValueError("bad input")
    assert not thread.is_alive()
    assert "simsim_slow_import" in sys.modules
