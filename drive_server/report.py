"""python -m drive_server.report RUN_DIR [RUN_DIR ...] [--out DIR] [--video OUT.mp4]

See a drive after the fact. For each run folder: one self-contained HTML page (plots embedded
as PNG data URIs, no external files: it can be mailed), RUN_DIR/report.html, or DIR/<run>.html
with --out. With two or more runs also compare.html (the same plots overlaid) in --out or the
first run's folder. --video OUT.mp4: the recorded frames (--record-frames) as an MP4 at the
recorded rate with the numbers on it. --json OUT: the numbers behind the pages, strict JSON.

Works on run folders from older versions (missing columns are named on the page and on
stderr), on runs cut short (no summary.json, a cut last line) and on empty runs. A path that is
not a run folder: one line on stderr, exit status 2.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m drive_server.report",
                                description="HTML reports (and a video) of drive-server run folders.")
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folder(s), e.g. runs/20261212-203144-1")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write the pages here (DIR/<run>.html, DIR/compare.html) instead of the run folders")
    p.add_argument("--video", default=None, metavar="OUT.mp4",
                   help="also an MP4 of the recorded frames (several runs: OUT-<run>.mp4 each)")
    p.add_argument("--video-scale", type=int, default=2, metavar="K",
                   help="video size: K x 320x160 (default 2, so that the numbers are legible)")
    p.add_argument("--json", default=None, metavar="OUT.json", help="also the numbers behind the pages, as JSON")
    p.add_argument("--plots-dir", default=None, metavar="DIR",
                   help="also save every plot as a PNG there (<run>-<plot>.png, compare-<plot>.png)")
    p.add_argument("--no-cte", action="store_true",
                   help="skip rebuilding the cross-track error of built-in simulator runs (saves ~3 s a run)")
    p.add_argument("--quiet", action="store_true", help="no notes on stderr")
    return p


def _clean(value):
    """JSON-safe: NaN/inf become null (strict JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _unique_names(runs) -> list[str]:
    seen: dict[str, int] = {}
    names = []
    for r in runs:
        n = seen.get(r.name, 0) + 1
        seen[r.name] = n
        names.append(r.name if n == 1 else f"{r.name}-{n}")
    return names


def _rebuild(rebuild_cte, run):
    try:
        return rebuild_cte(run)
    except Exception as exc:  # noqa: BLE001 - a failed rebuild must not cost the report
        run.notes.append(f"cross-track error over time: the rebuild failed ({type(exc).__name__}: {exc})")
        return None


def _save_plots(folder: str | None, prefix: str, plots) -> None:
    if not folder:
        return
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    for p in plots:
        if p.png is not None:
            (out / f"{prefix}-{p.key}.png").write_bytes(p.png)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from drive_server.reporting.rundata import RunError, load_run

    try:
        runs = [load_run(p) for p in args.runs]
    except RunError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out_dir = Path(args.out) if args.out else None
    if out_dir is not None:
        if out_dir.exists() and not out_dir.is_dir():
            print(f"error: --out {out_dir}: exists and is not a folder", file=sys.stderr)
            return EXIT_BAD_INPUT
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            print(f"error: cannot create --out {out_dir}: {exc.strerror or exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    if args.video and not args.video.lower().endswith(".mp4"):
        print(f"error: --video {args.video}: give a file name ending in .mp4", file=sys.stderr)
        return EXIT_BAD_INPUT

    from drive_server.reporting import page, plots
    from drive_server.reporting.simtrace import rebuild_cte

    names = _unique_names(runs)
    traces = []
    numbers = []
    written: list[Path] = []
    for run, name in zip(runs, names):
        t0 = time.perf_counter()
        trace = None if args.no_cte else _rebuild(rebuild_cte, run)
        if args.no_cte and run.is_builtin():
            run.notes.append("cross-track error over time: skipped (--no-cte)")
        traces.append(trace)
        run_plots = plots.all_plots([run], [trace] if run.is_builtin() else None)
        _save_plots(args.plots_dir, name, run_plots)
        picture, picture_note = page.sim_picture(run) if run.is_builtin() else (None, "")
        doc = page.run_page(run, run_plots, trace, picture, picture_note)
        target = (out_dir / f"{name}.html") if out_dir else (run.dir / "report.html")
        try:
            target.write_text(doc, encoding="utf-8")
        except OSError as exc:
            print(f"error: cannot write {target}: {exc.strerror or exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        written.append(target)
        if not args.quiet:
            notes = list(run.notes) + (trace.notes if trace else []) + [n for p in run_plots for n in p.notes]
            for note in dict.fromkeys(notes):
                print(f"note: {run.name}: {note}", file=sys.stderr)
        print(f"report: {target} ({run.n} frames, {time.perf_counter() - t0:.1f} s)", flush=True)
        numbers.append({"run_dir": str(run.dir), "report": str(target), "csv": run.stats(),
                        "summary_json": run.has_summary, "missing_columns": run.missing_columns,
                        "notes": list(dict.fromkeys(run.notes + (trace.notes if trace else []))),
                        "cte": None if trace is None or trace.mean_abs_cte_m is None else
                        {"mean_abs_cte_m": trace.mean_abs_cte_m, "max_abs_cte_m": trace.max_abs_cte_m,
                         "verified_frames": trace.verified_frames}})
    if len(runs) >= 2:
        t0 = time.perf_counter()
        cmp_plots = plots.all_plots(runs, traces if any(r.is_builtin() for r in runs) else None)
        _save_plots(args.plots_dir, "compare", cmp_plots)
        doc = page.compare_page(runs, cmp_plots, traces)
        target = (out_dir or runs[0].dir) / "compare.html"
        target.write_text(doc, encoding="utf-8")
        written.append(target)
        print(f"comparison: {target} ({len(runs)} runs, {time.perf_counter() - t0:.1f} s)", flush=True)
    status = 0
    if args.video:
        from drive_server.reporting.video import VideoError, make_video

        base = Path(args.video)
        for run, name, num in zip(runs, names, numbers):
            path = base if len(runs) == 1 else base.with_name(f"{base.stem}-{name}{base.suffix}")
            try:
                res = make_video(run, path, scale=args.video_scale)
            except VideoError as exc:
                print(f"error: {exc}", file=sys.stderr)
                status = EXIT_BAD_INPUT
                continue
            num["video"] = {"path": str(res.path), "frames": res.frames, "fps": res.fps,
                            "width": res.size[0], "height": res.size[1], "missing_frames": res.missing_frames}
            extra = f", {res.missing_frames} without a readable JPEG (dark)" if res.missing_frames else ""
            print(f"video: {res.path} ({res.frames} frames at {res.fps:.2f} fps, {res.size[0]}x{res.size[1]}"
                  f"{extra}; encoded in {res.seconds:.1f} s, {res.frames / max(res.seconds, 1e-9):.0f} frames/s)",
                  flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(_clean({"runs": numbers}), indent=2, allow_nan=False) + "\n",
                                   encoding="utf-8")
    return status


if __name__ == "__main__":
    sys.exit(main())
