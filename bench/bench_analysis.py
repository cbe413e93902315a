"""Analysis time vs. plain MCAP decode time for the 20 s, 1 kHz paper run (issue 4).

    .venv/bin/python bench/bench_analysis.py [BAG] [--repeat N] [--json FILE]

Without BAG it first writes config/paper_stuck.yaml's run (20001 samples, ~160k messages) to a
temporary file. It measures, in this process with every import done beforehand:

* decode : the mcap reader with mcap_ros2's DecoderFactory, iterating
           ``iter_decoded_messages()`` over all messages (every message decoded, nothing else);
* analyze: ``hyst_adaptive.analysis.analyze.analyze_file`` (read + every metric, verdict and timing
           number that ``analyze --json`` writes; no plots);

and, as separate processes (interpreter start and imports included), ``hyst-adaptive analyze
BAG --json`` vs. a ``python -c`` running the same decode loop. The issue asks analyze <= 2 x
decode. The minimum of N repeats is reported (the machine is shared; minima are the most stable).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DECODE_SNIPPET = """
import sys, warnings
warnings.simplefilter('ignore')
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
n = 0
with open(sys.argv[1], 'rb') as f:
    for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
        n += 1
print(n)
"""


def decode_all(path) -> int:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    n = 0
    with open(path, "rb") as f:
        for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            n += 1
    return n


def iterate_raw(path) -> int:
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def timed(fn, repeat):
    out, val = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        val = fn()
        out.append(time.perf_counter() - t0)
    return out, val


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bag", nargs="?")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("--no-subprocess", action="store_true")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    tmp = None
    if args.bag:
        bag = Path(args.bag)
    else:
        from hyst_adaptive.core.config import load_scenario
        from hyst_adaptive.record import write_simulation
        from hyst_adaptive.core.simulator import simulate
        tmp = tempfile.TemporaryDirectory()
        bag = Path(tmp.name) / "paper_stuck.mcap"
        print("writing the paper run (config/paper_stuck.yaml) ...", file=sys.stderr)
        write_simulation(simulate(load_scenario(ROOT / "config" / "paper_stuck.yaml")), bag)
    # warm every import (sympy, rosbags, mcap_ros2) so that only the work is timed
    import mcap_ros2.decoder  # noqa: F401
    from hyst_adaptive.analysis.analyze import analyze_file
    from hyst_adaptive.record import read_recording
    from hyst_adaptive.core.config import Scenario  # noqa: F401

    dec, n_dec = timed(lambda: decode_all(bag), args.repeat)
    raw, n_raw = timed(lambda: iterate_raw(bag), args.repeat)
    rd, rec = timed(lambda: read_recording(bag), args.repeat)
    an, res = timed(lambda: analyze_file(bag), args.repeat)
    assert n_dec == n_raw == rec.message_count == res["messages"]
    nums = {
        "bag": str(bag), "file_size": bag.stat().st_size, "messages": n_dec,
        "samples": res["samples"],
        "decode_mcap_ros2_s": min(dec), "iterate_mcap_raw_s": min(raw),
        "read_recording_s": min(rd), "analyze_s": min(an),
        "decode_all_runs_s": dec, "analyze_all_runs_s": an,
        "ratio_analyze_to_decode": min(an) / min(dec),
        "columnar_bytes": sum(tc.nbytes for tc in rec.topics.values()),
    }
    nums["bytes_per_float64_sample"] = nums["columnar_bytes"] / max(
        sum(tc.values.size for tc in rec.topics.values() if tc.values is not None), 1)
    if not args.no_subprocess:
        exe = ROOT / ".venv" / "bin" / "hyst-adaptive"
        py = ROOT / ".venv" / "bin" / "python"
        env = dict(os.environ, PYTHONWARNINGS="ignore")
        with tempfile.TemporaryDirectory() as td:
            js = Path(td) / "a.json"
            cli, _ = timed(lambda: subprocess.run([str(exe), "analyze", str(bag), "--json",
                                                   str(js), "--quiet"], check=True,
                                                  capture_output=True, env=env), args.repeat)
            sub, _ = timed(lambda: subprocess.run([str(py), "-c", DECODE_SNIPPET, str(bag)],
                                                  check=True, capture_output=True, env=env),
                           args.repeat)
        nums.update({"cli_analyze_process_s": min(cli), "decode_process_s": min(sub),
                     "ratio_process": min(cli) / min(sub)})
    print(f"recording          : {bag} ({nums['file_size'] / 1e6:.1f} MB, {n_dec} messages, "
          f"{nums['samples']} samples)")
    print(f"mcap decode (all)  : {nums['decode_mcap_ros2_s']:.3f} s   "
          f"(median {statistics.median(dec):.3f}; raw iteration without decoding "
          f"{nums['iterate_mcap_raw_s']:.3f} s)")
    print(f"columnar read      : {nums['read_recording_s']:.3f} s   "
          f"({nums['columnar_bytes'] / 1e6:.1f} MB of arrays, "
          f"{nums['bytes_per_float64_sample']:.1f} B per float64 sample incl. time stamps)")
    print(f"analyze (no plots) : {nums['analyze_s']:.3f} s   "
          f"(median {statistics.median(an):.3f})")
    print(f"ratio analyze / decode (in process): {nums['ratio_analyze_to_decode']:.3f}  "
          f"(limit 2)")
    if "ratio_process" in nums:
        print(f"ratio as processes : {nums['ratio_process']:.3f}  (hyst-adaptive analyze "
              f"--json {nums['cli_analyze_process_s']:.2f} s vs decode script "
              f"{nums['decode_process_s']:.2f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(nums, indent=2))
    if tmp is not None:
        tmp.cleanup()
    return 0 if nums["ratio_analyze_to_decode"] <= 2.0 else 1


if __name__ == "__main__":
    sys.exit(main())
