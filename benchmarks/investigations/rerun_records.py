"""Register calibration records' cases again with this tree and compare the verdicts: what a pipeline change
does to the registrations it reaches, without collecting every record again.

    python benchmarks/investigations/rerun_records.py runs/confidence_steps/records.jsonl --mode gravity --unflagged

Selects the records of ``bufferx calibrate`` (``--mode``: the mode of the pose kept; ``--unflagged``: only those
not judged a success; ``--preset``), rebuilds each simulated case from its split and index
(``training.calibration.synthetic_cases`` with the default split sizes, or ``--calibration-pairs`` /
``--heldout-pairs``) and registers it as the collection does (``register_record``). Prints one line per record,
right / flagged / confidence before and after, and the counts of each change.
"""
from __future__ import annotations

import argparse
import collections
from pathlib import Path

from bufferx.training import calibration


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("records", help="records.jsonl of bufferx calibrate")
    parser.add_argument("--mode", choices=("gravity", "lrf"), help="only records whose kept pose is in this mode")
    parser.add_argument("--unflagged", action="store_true", help="only records not judged a success")
    parser.add_argument("--preset", action="append", help="only these presets (repeatable)")
    parser.add_argument("--calibration-pairs", type=int, default=204)
    parser.add_argument("--heldout-pairs", type=int, default=50)
    parser.add_argument("--negative-every", type=int, default=4)
    parser.add_argument("--limit", type=int, help="at most this many records (the first selected)")
    args = parser.parse_args()
    records = [r for r in calibration.read_records(Path(args.records)) if "evidence" in r and r.get("split") != "shared"
               and (args.mode is None or r.get("mode") == args.mode)
               and (not args.unflagged or not r.get("pipeline_success"))
               and (args.preset is None or r["preset"] in args.preset)]
    records = records[:args.limit] if args.limit is not None else records
    cases = {case.case_id: case
             for split, n in (("calibration", args.calibration_pairs), ("heldout", args.heldout_pairs))
             for case in calibration.synthetic_cases(split, n, args.negative_every)}
    changes: collections.Counter = collections.Counter()
    for record in records:
        case = cases.get(record["case_id"])
        if case is None:
            print(f"{record['case_id']}: not among the cases of these split sizes, skipped")
            continue
        source, target, T_gt, thresholds, _ = calibration.build_case(case)
        again = calibration.register_record(source, target, T_gt, thresholds, record["preset"],
                                            {"case_id": record["case_id"], "kind": record["kind"]})
        before = (record["correct"], record["pipeline_success"])
        after = (again["correct"], again["pipeline_success"])
        changes[(before, after)] += 1
        print(f"{record['case_id']} {record['preset']}: right {before[0]} -> {after[0]}, flagged {before[1]} -> "
              f"{after[1]}, confidence {record['pipeline_confidence']:.3f} -> {again['pipeline_confidence']:.3f}",
              flush=True)
    print()
    for (before, after), count in sorted(changes.items()):
        print(f"right / flagged {before[0]} / {before[1]} -> {after[0]} / {after[1]}: {count}")


if __name__ == "__main__":
    main()
