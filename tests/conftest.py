"""Fixtures shared by the test modules."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from recordings import RecordingFactory

from sixaxis.supervisor import Supervisor


@pytest.fixture
def supervisors() -> Iterator[list[Supervisor]]:
    """Supervisors made by a test, their children killed at teardown even when the test
    fails (a leaked child would outlive the test run)."""
    made: list[Supervisor] = []
    yield made
    for sup in made:
        for child in sup.children:
            if child.proc is not None and child.proc.poll() is None:
                child.proc.kill()
                child.proc.wait()


@pytest.fixture(scope="session")
def daemon_recordings(tmp_path_factory: pytest.TempPathFactory) -> RecordingFactory:
    """Recordings made by `sixaxis run` on the simulated sensor, one run per distinct
    set of sources, shared by the whole session (tests/recordings.py)."""
    return RecordingFactory(tmp_path_factory.mktemp("daemon-recordings"))
