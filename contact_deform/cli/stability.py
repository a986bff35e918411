"""``contact-deform-stability --out DIR``: the eight hard cases on every applicable scene.

Writes DIR/stability.json (case -> scene -> pass and figures, plus "summary") and
DIR/stability.md. ``--small`` runs the small scene variants with shorter cases (the tests);
``--long-steps`` shortens the 100,000-step long run. Exit status 0 only if every case passed.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def main(argv=None) -> int:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    p = argparse.ArgumentParser(prog="contact-deform-stability", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--small", action="store_true", help="small scene variants, short cases")
    p.add_argument("--scenes", nargs="+", default=["jelly", "duck", "hand"])
    p.add_argument("--cases", nargs="+", default=None, help="subset of the case names")
    p.add_argument("--long-steps", type=int, default=None,
                   help="steps of the long run (default 100000; 2000 with --small)")
    p.add_argument("--fields", choices=["auto", "shipped", "synthetic", "none"], default="auto",
                   help="auto: shipped models where present, else analytic stand-ins")
    a = p.parse_args(argv)
    from ..dynamics.stability import CASES, run_suite, to_markdown

    cases = tuple(a.cases) if a.cases else CASES
    bad = set(cases) - set(CASES)
    if bad:
        p.error(f"unknown cases {sorted(bad)}; expected some of {list(CASES)}")
    steps = a.long_steps if a.long_steps is not None else (2000 if a.small else 100_000)
    res = run_suite(a.scenes, "small" if a.small else "full", a.small, steps, a.fields, cases)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "stability.json").write_text(json.dumps(res, indent=2, default=float))
    (a.out / "stability.md").write_text(to_markdown(res))
    print(f"wrote {a.out / 'stability.json'} and stability.md: "
          f"{'PASS' if res['summary']['passed'] else 'FAIL'}")
    return 0 if res["summary"]["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
