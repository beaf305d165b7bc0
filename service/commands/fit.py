"""``tubecast fit``: class-level θ fitted offline to a recording (docs/calibration.md)."""

from __future__ import annotations

import argparse
import sys


def fit(args: argparse.Namespace) -> int:
    """``tubecast fit``: class-level θ from a recording, printed and optionally written."""
    from ..core.fit import Bounds
    from ..recording_fit import fit_recording, hyper_json, save_hyper

    bounds = None
    if args.max_speed is not None or args.max_accel is not None:
        if args.max_speed is None or args.max_accel is None:
            print("tubecast fit: give both --max-speed and --max-accel", file=sys.stderr)
            return 2
        bounds = Bounds.physical(args.max_speed, args.max_accel)
    try:
        hyper, summary = fit_recording(
            args.recording,
            window=args.window,
            step=args.step,
            bounds=bounds,
            progress=lambda line: print(f"tubecast fit: {line}", file=sys.stderr),
            prior_mean="window" if args.prior_mean == "window" else "zero",
        )
    except (OSError, ValueError) as e:
        print(f"tubecast fit: {e}", file=sys.stderr)
        return 1
    print(hyper_json(hyper, summary), end="")
    if args.out:
        save_hyper(hyper, args.out, summary)
        print(
            f"tubecast fit: wrote {args.out} (use: tubecast serve --hyper {args.out})",
            file=sys.stderr,
        )
    return 0
