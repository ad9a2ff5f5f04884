"""Lab tools: what a lab person runs on recordings after a run.

`sixaxis report`, `calibrate`, `redecode` and `waves` are thin entry points
(sixaxis/commands/) over the modules here. Shared by all of them:
`lab.inputs` (open a recording, one-line errors naming what is missing),
`lab.progress` (a bar with rate and ETA on a terminal, plain lines otherwise) and
`lab.plots` (matplotlib, the optional `sixaxis[plots]` extra).
"""
