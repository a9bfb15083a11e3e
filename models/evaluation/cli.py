"""What the report commands (models.evaluation.closedloop, models.evaluation.feedback) share: check the inputs, run,
print a Markdown table, optionally write the results as JSON (each entry with the command's options, so that a
result file says how it was made); one-line errors with exit status 2."""
from __future__ import annotations

import json
import sys
from argparse import Namespace
from pathlib import Path
from typing import Callable


def report_command(prog: str, paths: list[str], compute: Callable[[], list[dict]],
                   table: Callable[[list[dict]], str], json_path: str | None,
                   options: Namespace | None = None) -> int:
    """`options`: the parsed command line; with `json_path`, every entry gains `run`: {"command": prog, and each
    option by its argparse name}, the same in every entry (the file stays a list, as its readers expect)."""
    for path in paths:
        if not Path(path).exists():
            print(f"{prog}: {path} does not exist", file=sys.stderr)
            return 2
    try:
        results = compute()
    except (ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    print(table(results))
    if json_path:
        if options is not None:
            run = {"command": f"python -m models.{prog}", **vars(options)}
            results = [{**r, "run": run} for r in results]
        Path(json_path).write_text(json.dumps(results, indent=2, allow_nan=False) + "\n")
    return 0
