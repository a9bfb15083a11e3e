"""Simulator recordings: the one driving_log.csv reader (drivelog) and the data command (data:
check, summarize, manifest, the public sources and the scripts that rebuild them)."""
