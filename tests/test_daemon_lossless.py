"""`sixaxis run` replaying as fast as it goes (`speed=0`) with `bus.lossless = true`: the
slowest service sets the pace (back-pressure) and no sample is lost on the way."""

from __future__ import annotations

import numpy as np
from recordings import RecordingFactory

from recording import reader
from wire.messages import TOPIC_DECODED, TOPIC_FORCES, TOPIC_STATUS, Status


def test_replay_at_speed_0_through_the_whole_daemon_loses_nothing(
        daemon_recordings: RecordingFactory) -> None:
    source = daemon_recordings.get()  # 6 s of 1 kHz data made by the daemon itself
    duration = 3.0  # the assertions scale with it: 3 s at speed 0 is > 9 s of data
    path = daemon_recordings.get(daq=f"replay://{source}?speed=0&loop=true", imu="",
                                 duration_s=duration, extra="[bus]\nlossless = true\n")
    data = reader.load(path)
    # Samples in: what the acquisition published, from its final status.
    acq = [m for m in data[TOPIC_STATUS].messages
           if isinstance(m, Status) and m.component == "acquire"]
    published = acq[-1].counters["force_samples"]
    assert "acquisition ended" in acq[-1].text
    # Far faster than real time, so the queues did fill and the publishers had to wait.
    assert published > 3 * duration * 1000, published
    for topic in (TOPIC_FORCES, TOPIC_DECODED):
        idx = data[topic].sample_index
        assert np.array_equal(idx, np.arange(published)), (
            f"{topic}: {idx.size} of {published} samples, "
            f"{published - np.unique(idx).size} missing")
