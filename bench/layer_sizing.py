#!/usr/bin/env python
"""How the delay-aware boundary layer's sizing trades smoothness for tracking, in the twin.

    .venv/bin/python bench/layer_sizing.py DIR [--glob 'rt_1000_*.mcap']
        [--variant 4:0.07 --variant 2:0.07 ...] [--no-widen]

DIR is what ``bench/realtime.py --keep DIR`` left: realtime recordings and their scenario files.
Each recording's measured timing (its ticks, per-sample loop delays and lost outputs) is replayed
in ``simulate`` (the twin, ``--timing-from``) once per variant W:C, where the layer is sized
for the mean + W mean deviations of the loop delay (``LoopDelay.SPREAD_WEIGHT``) at C s of delay
per unit of epsilon (``COVERED_DELAY`` without the predictor); ``--no-widen`` adds a variant
without the widening. Prints, per variant and recording, the tracking verdict (T tracks, n does
not), max |y - y_r| after settling and RMS z1 over the last 25 %. A measurement, not a test.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import hyst_adaptive.core.delay as delay  # noqa: E402
from hyst_adaptive.analysis.deadlines import loop_timing  # noqa: E402
from hyst_adaptive.core.config import Scenario, load_scenario  # noqa: E402
from hyst_adaptive.record import read_recording  # noqa: E402

sys.path.insert(0, str(ROOT / "bench"))
from realtime import kept_run, twin_summary  # noqa: E402


def variant(text: str) -> tuple[float, float]:
    try:
        w, c = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--variant {text!r}: give W:C, e.g. 4:0.07") from None
    if w < 0 or c <= 0:
        raise argparse.ArgumentTypeError(f"--variant {text!r}: W >= 0 and C > 0")
    return w, c


def twin(out: Path, timing, widen: bool) -> str:
    cfg, rate = kept_run(out)
    raw = load_scenario(cfg).replace(dt=1.0 / rate).to_dict()
    raw["controller"].setdefault("delay", {})["widen_layer"] = widen
    s = twin_summary(Scenario.from_dict(raw), timing)
    tr = s["tracking"]
    verdict = {True: "T", False: "n", None: "-"}[tr["tracks"]]
    return f"{verdict} {tr.get('max_abs_error') or float('nan'):.3f} / {s['rms_z1_last25']:.2e}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--glob", default="rt_*.mcap")
    ap.add_argument("--variant", type=variant, action="append")
    ap.add_argument("--no-widen", action="store_true")
    args = ap.parse_args(argv)
    outs = sorted(args.dir.glob(args.glob))
    if not outs:
        print(f"layer_sizing: no recordings {args.glob} in {args.dir}", file=sys.stderr)
        return 2
    timings = {}
    for out in outs:
        with contextlib.redirect_stderr(io.StringIO()):     # the reader's progress lines
            timings[out] = loop_timing(read_recording(out))
    variants = [(f"mean + {w:g} dev, {c:g}", w, c, True)
                for w, c in (args.variant or [(delay.LoopDelay.SPREAD_WEIGHT,
                                               delay.COVERED_DELAY[False])])]
    if args.no_widen:
        variants.append(("no widening", 0.0, 1.0, False))
    print("| layer sized for | " + " | ".join(o.name for o in outs) + " |")
    print("|---|" + "---|" * len(outs))
    for name, w, c, widen in variants:
        delay.LoopDelay.SPREAD_WEIGHT = w
        delay.COVERED_DELAY[False] = c
        cells = [twin(out, timing, widen) for out, timing in timings.items()]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
