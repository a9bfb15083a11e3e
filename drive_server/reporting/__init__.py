"""Reports after a run (python -m drive_server.report): reading run folders, plots, HTML pages,
the cross-track error of built-in simulator runs, and MP4 videos with the numbers drawn on."""
