"""A recording of the daemon rewritten for Foxglove (`sixaxis export IN -o OUT --foxglove`).

The daemon's MCAP files carry CBOR, which Foxglove cannot decode. The export streams
the recording message by message (memory does not grow with its length) through the
same per-sample channels as the live bridge (`viz.channels`): every sample by default,
or decimated to `max_rate_hz`. It adds the simulated truth and the error of eq. 39
(/reference, /error) when the recording is of the `sim://` source, the world -> ground
transform for the 3D panel, and keeps the configuration and calibration attachments.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from lab.inputs import LabInputError, open_run, sim_scenario
from recording import reader
from recording.writer import CALIBRATION_ATTACHMENT, CONFIG_ATTACHMENT
from viz.channels import FoxgloveChannels, Reference
from wire import codec
from wire.messages import TOPIC_DECODED, TOPIC_VIEW

PROFILE = "sixaxis-foxglove"


class ExportError(ValueError):
    """An export that cannot be done; str() is one line naming the file."""


@dataclass
class ExportStats:
    input: Path
    output: Path
    messages_in: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    seconds: float = 0.0
    messages_out: dict[str, int] = field(default_factory=dict)  # per Foxglove topic
    reference: bool = False  # /reference and /error written (a sim:// recording)

    @property
    def mb_per_s(self) -> float:
        """Input MB per second of export."""
        return self.bytes_in / 1e6 / self.seconds if self.seconds > 0 else 0.0


def _first_decoded_index(path: Path) -> int:
    for msg in reader.iter_messages(path, topics=[TOPIC_DECODED]):
        return int(msg.header.first_sample)
    return 0


def export_foxglove(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
                    max_rate_hz: float = 0.0, overwrite: bool = False,
                    progress: reader.Progress | None = None) -> ExportStats:
    """Write `src` (a recording of the daemon) as Foxglove channels to `dst`."""
    src_p, dst_p = Path(src), Path(dst)
    try:
        run = open_run(src_p, need=(), want=())
    except LabInputError as exc:
        raise ExportError(str(exc)) from None
    if dst_p.exists() and dst_p.resolve() == src_p.resolve():
        raise ExportError(f"{dst_p}: the output would overwrite the input")
    if dst_p.exists() and not overwrite:
        raise ExportError(f"{dst_p}: exists (give --force to replace it)")
    if not dst_p.parent.is_dir():
        raise ExportError(f"{dst_p}: no such folder {dst_p.parent}")
    stats = ExportStats(src_p, dst_p, bytes_in=src_p.stat().st_size)
    scenario = sim_scenario(run.config)
    reference = None
    if scenario is not None and run.rate_hz > 0:
        span_s = (run.info.end_ns - run.info.start_ns) / 1e9 + 1.0
        reference = Reference(scenario, span_s, _first_decoded_index(src_p) / run.rate_hz)
    stats.reference = reference is not None
    total = sum(n for topic, n in run.info.message_counts.items() if topic != TOPIC_VIEW)
    t0 = time.perf_counter()
    context = foxglove.Context()
    try:
        writer = foxglove.open_mcap(
            dst_p, allow_overwrite=overwrite, context=context,
            writer_options=MCAPWriteOptions(compression=MCAPCompression.Zstd,
                                            profile=PROFILE))
    except Exception as exc:  # the SDK's own error types (an OSError underneath)
        raise ExportError(f"{dst_p}: cannot write: {exc}") from None
    try:
        channels = FoxgloveChannels(context, max_rate_hz=max_rate_hz, gravity=run.gravity.tolist(),
                                    reference=reference)
        for name in (CONFIG_ATTACHMENT, CALIBRATION_ATTACHMENT):
            data = run.info.attachments.get(name)
            if data:
                writer.attach(log_time=run.info.start_ns, create_time=run.info.start_ns,
                              name=name, media_type="application/toml", data=data)
        writer.write_metadata("sixaxis.export", {
            "source": str(src_p.name), "max_rate_hz": f"{max_rate_hz:g}",
            "reference": "simulated truth (sim://)" if reference is not None else "none"})
        channels.publish_static(run.info.start_ns)
        for raw in reader.iter_raw(src_p):
            if raw.topic == TOPIC_VIEW:  # a decimated copy of decoded: nothing new
                continue
            try:
                msg = codec.decode(raw.topic, raw.payload)
            except codec.DecodeError:
                continue  # a foreign or damaged message: the recording's readers skip it too
            channels.publish(msg)
            stats.messages_in += 1
            if progress is not None:
                progress(stats.messages_in, total)
    except reader.RecordingError as exc:
        writer.close()
        dst_p.unlink(missing_ok=True)  # no half export that looks complete
        raise ExportError(str(exc).splitlines()[0]) from None
    except BaseException:
        writer.close()
        dst_p.unlink(missing_ok=True)
        raise
    writer.close()
    stats.seconds = time.perf_counter() - t0
    stats.messages_out = dict(channels.counters)
    stats.bytes_out = dst_p.stat().st_size
    return stats
