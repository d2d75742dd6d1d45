"""The core's own commands: ``wtfg replay``, ``wtfg recover``, ``wtfg figures``."""

from __future__ import annotations


def _replay(args) -> int:
    from wtfg.replay import replay_log

    r = replay_log(args.log, progress=not args.quiet)
    print(f"wtfg replay: {r.log}, {r.steps} steps re-estimated from the logged sensors and actions")
    width = max(map(len, r.mean_diff), default=9)
    print(f"  {'estimator':<{width}}  max |Δ mean|   max |Δ cov|")
    for n in r.mean_diff:
        print(f"  {n:<{width}}  {r.mean_diff[n]:.3e}     {r.cov_diff[n]:.3e}")
    ok = r.max_mean_diff <= args.tolerance and r.max_cov_diff <= args.tolerance
    print(f"  {'identical' if ok else 'DIFFERENT'} within tolerance {args.tolerance:g}")
    return 0 if ok else 1


def add_replay(sub) -> None:
    replay = sub.add_parser(
        "replay", help="re-run estimation from a run log and report the difference to the logged beliefs",
        description="Feeds the sensor and action topics of an MCAP run log back into the graph of the task the "
        "log names and compares the re-estimated beliefs with the logged ones.",
    )
    replay.add_argument("log", help="an MCAP run log written by wtfg")
    replay.add_argument("--tolerance", type=float, default=1e-9,
                        help="largest accepted difference (default: %(default)s)")
    replay.add_argument("--quiet", action="store_true", help="no progress bar")
    replay.set_defaults(func=_replay)


def _recover(args) -> int:
    from wtfg.runlog import recover

    out, kept = recover(args.log, args.out)
    print(f"wtfg recover: {kept} messages of {args.log} rewritten as the finished MCAP file {out}")
    return 0


def add_recover(sub) -> None:
    rec = sub.add_parser(
        "recover", help="rewrite an interrupted run log (NAME.mcap.part) as a finished MCAP file",
        description="A run that was killed leaves its log as NAME.mcap.part: whole steps up to the last one "
        "flushed, but no index or footer, which wtfg reads and other MCAP readers refuse. This rewrites it, "
        "every complete message kept, as NAME.mcap, which any MCAP reader (the mcap library, Foxglove) opens.",
    )
    rec.add_argument("log", help="the interrupted log (NAME.mcap.part), or any wtfg run log")
    rec.add_argument("--out", default=None, help="the file to write (default: LOG without .part)")
    rec.set_defaults(func=_recover, out_folder=_no_folder)


def _figures(args) -> int:
    from wtfg.figures import draw_figures

    made = draw_figures(args.dir, args.out)
    print(f"wtfg figures: {len(made['figures'])} files; results page {made['page']}")
    return 0


def add_figures(sub) -> None:
    fig = sub.add_parser(
        "figures", help="draw the result panels (performance, training, generalisation, OOD) and a results page",
        description="Reads the tables `wtfg eval` wrote (and any training curve.csv) under DIR; writes PNG and PDF "
        "panels and results.md.",
    )
    fig.add_argument("dir", help="a folder written by `wtfg eval` (or a parent of several)")
    fig.add_argument("--out", default=None, help="where to write (default: DIR/figures)")
    fig.set_defaults(func=_figures, out_folder=_no_folder)


def _no_folder(args):
    """``None``: the command claims no output folder (``recover`` writes one file; ``figures`` validates its
    input before it creates its folder, and redraws everything from the tables when rerun)."""
    return None
