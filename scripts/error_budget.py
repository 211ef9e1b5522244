"""Error budget of the blind test: which calibrated property moves D1 and D2, and by how much.

    python scripts/error_budget.py BT_DIR [--model carriage|halfcar]
                                   [--cases pipeline,true:m_b,true:globals+true:locals,...]
                                   [--cache FILE]

Starts from the properties ``railopt assess`` uses (vehicle globals calibrated once on
four batches, every batch's runs calibrated by IPOPT, then refined on the within-bogie
agreement, :mod:`railopt.refine`; the half-car keeps the site-mean masses, Section 6.2),
then swaps parts of them for the truth of ``truth.json``, one case
per comma-separated entry, ``+`` joining swaps:

* ``pipeline``: nothing swapped (the numbers of ``make run``);
* ``true:KEY``: the true value of one global (``k_p``, ``m_b``, ...);
* ``true:globals``, ``true:masses`` (m_v, I_v per run), ``true:speeds``,
  ``true:locals`` (masses and speeds);
* ``calibrated:masses``: the carriage calibration's masses (for the half-car, which
  otherwise keeps the site means).

For every case: APs, MR-IL (:func:`railopt.influence.mr_il`, no bootstrap), D1 and D2 of
the route :func:`railopt.damage.damage` picks against the site's healthy batches, and
their errors against ``d1_true`` / ``d2_true`` (read only to swap and to score).
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from railopt.assess import batch_properties, fleet_globals, with_fleet_globals  # noqa: E402
from railopt.batch import read_batch, read_truth  # noqa: E402
from railopt.damage import damage  # noqa: E402
from railopt.influence import mr_il  # noqa: E402
from railopt.profiles import profile_batch  # noqa: E402
from railopt.properties import Properties, RunProperties  # noqa: E402

GROUPS = {"locals": ("masses", "speeds")}


def pipeline_properties(batches) -> dict:
    """Per batch name: the carriage calibration's Properties (fleet globals), refined on
    the within-bogie agreement, as assess."""
    return {
        Path(path).name: batch_properties(b)[1]
        for path, b in with_fleet_globals(batches, fleet_globals(batches))
    }


def swapped(props: Properties, batch, truth, model: str, case: str) -> Properties:
    """``props`` with the parts named in ``case`` (see module doc) taken from the truth."""
    swaps = [s for s in case.split("+") if s != "pipeline"]
    for s in list(swaps):
        if s.removeprefix("true:") in GROUPS:
            swaps += [f"true:{g}" for g in GROUPS[s.removeprefix("true:")]]
    glob = dict(props.global_)
    gt = dict(truth.get("global_actual") or {})
    runs = []
    masses = "calibrated" if model == "carriage" or "calibrated:masses" in swaps else "site"
    if "true:masses" in swaps:
        masses = "true"
    for r, t in zip(props.runs, truth["runs"], strict=True):
        local = {
            "true": {k: t[k] for k in r.local},
            "calibrated": dict(r.local),
            "site": {k: batch.vehicle.local_mean[k] for k in r.local},
        }[masses]
        v = t["speed_mps"] if "true:speeds" in swaps else r.speed_mps
        runs.append(RunProperties(r.file, local, v))
    for s in swaps:
        what = s.split(":", 1)[1] if ":" in s else s
        if s == "true:globals":
            glob |= gt
        elif s.startswith("true:") and what in gt:
            glob[what] = gt[what]
        elif what not in ("masses", "speeds", *GROUPS):
            raise SystemExit(f"error_budget: unknown swap {s!r}")
    return replace(props, global_=glob, runs=tuple(runs))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bt", help="folder of simulated batches (with truth.json)")
    ap.add_argument("--model", choices=("carriage", "halfcar"), default="carriage")
    ap.add_argument("--cases", default="pipeline,true:m_b,true:globals,true:globals+true:locals")
    ap.add_argument("--cache", default=None, help="pickle of the pipeline properties")
    args = ap.parse_args(argv)
    dirs = sorted(p for p in Path(args.bt).iterdir() if (p / "batch.json").exists())
    batches = [(str(p), read_batch(p)) for p in dirs]
    truths = {p.name: read_truth(p) for p in dirs}
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.exists():
        props = pickle.loads(cache.read_bytes())
    else:
        props = pipeline_properties(batches)
        if cache is not None:
            cache.write_bytes(pickle.dumps(props))
    print(f"{args.model}: max |D - d_true| (mean) over the damaged batches, points")
    for case in args.cases.split(","):
        ils = {}
        for path, b in batches:
            name = Path(path).name
            pr = swapped(props[name], b, truths[name], args.model, case)
            prof = profile_batch(b, pr, args.model)
            ils[name] = (b, mr_il(prof, b.site.bridge_length_m, site_id=b.site.id, n_boot=0))
        errs = []
        for name, (b, il) in ils.items():
            if b.site.healthy:
                continue
            base = [i for bb, i in ils.values() if bb.site.healthy and bb.site.id == b.site.id]
            d = damage(il, base)
            t = truths[name]
            errs.append((d.D1_percent - t["d1_true"], d.D2_percent - t["d2_true"]))
        e = np.abs(np.array(errs))
        print(
            f"{case:40s} D1 {e[:, 0].max():5.2f} ({e[:, 0].mean():4.2f})"
            f"  D2 {e[:, 1].max():5.2f} ({e[:, 1].mean():4.2f})  route {d.route}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
