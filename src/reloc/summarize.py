"""``python -m reloc.summarize <multirun folder> [--objective METRIC=WEIGHT,...] [--out DIR]``.

Ranks the jobs of a sweep and writes ``summary.csv``, ``summary.md`` and ``objective.png``
(:mod:`reloc.report.sweep_summary`); prints the table and the best job's full training command.
"""

import argparse
import sys
from collections.abc import Sequence

from reloc.experiment.objective import ObjectiveError
from reloc.report.sweep_summary import SummaryError, summarize


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m reloc.summarize", description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", help="a multirun folder (outputs/sweeps/<sweep>/<time>), or a folder of several")
    parser.add_argument("--objective", default=None, help="METRIC=WEIGHT,... of the final stage's validation metrics "
                        "to rank by (default: each job's recorded objective)")
    parser.add_argument("--out", default=None, help="where to write the summary files (default: the folder)")
    args = parser.parse_args(argv)
    try:
        s = summarize(args.folder, objective=args.objective, out=args.out)
    except (SummaryError, ObjectiveError) as e:
        print(f"reloc.summarize: error: {e}", file=sys.stderr)
        return 1
    print(s.files["md"].read_text(encoding="utf-8"))
    print("written: " + ", ".join(str(p) for p in s.files.values()))
    if s.best is None:
        print(f"reloc.summarize: error: no job under {s.folder} has finished yet ({s.counts_text()}): nothing to rank",
              file=sys.stderr)
        return 1
    print(f"\nbest (job {s.best.name}, objective {s.best.objective:.6g}):\n  {s.best_command()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
