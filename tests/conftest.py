"""Suite-wide: every test under tests/integration runs in one xdist group ("stack").

`make test` runs two workers (`-n 2 --dist loadgroup`): the group goes to one of them, one
test at a time, so two stacks never share the 2 cores (a realtime run's pace and a lockstep
run's start-up are theirs alone), while the unit tests fill the other worker. Without xdist
the mark does nothing.
"""

from __future__ import annotations

from pathlib import Path

import pytest

INTEGRATION = Path(__file__).parent / "integration"


def pytest_collection_modifyitems(config, items):
    for item in items:
        if INTEGRATION in Path(item.fspath).parents:
            item.add_marker(pytest.mark.xdist_group("stack"))
