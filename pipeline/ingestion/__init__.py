"""Ingest's library: planning what to read, preparing it on workers, spilling it, and recording it.

Why a room of its own rather than more of `pipeline.sources`: `sources` turns one recorded run into streams
on one time base (readers, unit conversion, resampling: `sources.episode.prepare_episode`) and knows nothing
of workers, scratch disks or the dataset writer. What is here composes it with `pipeline.parallel` (items
read on Ray or serially), the driver's spill to its own disk, and `pipeline.lerobot_io.writer` (the episodes
and features the writer takes): one floor above `sources` and `lerobot_io`, one below `stages/ingest.py`,
which only orders these calls and writes the outputs. `stages/real.py` runs the same code through the ingest
stage.

- `items`: the items (episode folders, or segments of long recordings) and reading each one;
- `spill`: the driver's scratch copy of each prepared episode, its summary, the writer's episodes;
- `record`: the provenance (meta/flexid.json) and the metrics (ingest.json), from the summaries.
"""
