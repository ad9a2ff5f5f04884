"""What Foxglove reads: the daemon's wire messages as per-sample Foxglove channels.

`viz.channels` turns wire messages into per-sample messages (JSON with a JSON Schema,
and Foxglove's own protobuf schemas for FrameTransform and Log); `viz.bridge` serves
them live over the Foxglove WebSocket protocol, `viz.export` writes them to an MCAP
file, `viz.layout` builds the layout of docs/foxglove-layout.json. Needs the
`foxglove-sdk` package (`pip install 'sixaxis[foxglove]'`, import name `foxglove`).
"""
