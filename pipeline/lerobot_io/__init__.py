"""Writing and reading LeRobot v3 datasets through lerobot itself (imported lazily: it costs ~3 s, 900 MB)."""
