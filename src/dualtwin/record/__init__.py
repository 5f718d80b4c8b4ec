"""Session recordings (`--record FILE.mcap`): the rings the sides put their records in (`ring.py`,
`records.py`), the writer's process that turns them into MCAP (`process.py`, `writer.py`), what the file
holds (`schemas.py`) and reading one back, whole or cut short (`reader.py`). Above `link/` only: a side's
own end of it is sides/recording.py, the figures of a recording experiments/session_report.py."""
