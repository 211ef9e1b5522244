"""What the alarm rule can promise a site, by the rule's own model: a design table.

For a site charted for ``--batches`` batches after its baselines, with each batch's own
sd σ (its runs and unit: ``assessment.json``'s interval less the shared part) and the
baselines' shared error τ (``baseline_sd_percent``; with a unit of the fleet per batch
about 2.6 points over √(number of baselines), 1.32 at four on
``docs/network-study.md``), the chance of a false alarm on a healthy site
(:func:`railopt.monitor.false_alarm_chance`) and the chance that a sudden loss of
``--loss`` % alarms within 4 batches (:func:`railopt.monitor.detection_delays`,
Monte Carlo), the limit set as ``ingest`` sets it at ``--guarantee``.

Usage::

    python scripts/alarm_design.py --page docs/alarm-design.md

No simulation: the model alone (seconds).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from railopt.monitor import (  # noqa: E402
    GUARANTEE,
    detection_delays,
    false_alarm_chance,
    limit_for_guarantee,
    loss_history,
)

#: Batch sds σ (points of D1): a batch of its baselines' own unit (0.5), a few runs or
#: noise (1, 1.5), a unit of the fleet per batch (2; 1.3-2.2 on the network page).
SIGMAS = (0.5, 1.0, 1.5, 2.0)
#: Baselines' shared errors τ (points): 2.2 / √n for n = 16, 8, 4 and 2 baselines of as
#: many units, and 0.3 (baselines of the batches' own units, the method's floor).
TAUS = (0.3, 0.55, 0.78, 1.1, 1.56)
DELAY_SIMS = 4000
#: The batch of the loss (0-based): the chart has forgotten its start by then (λ 0.2).
ONSET = 8


def cell(sigma: float, tau: float, loss: float, batches: int, guarantee: float) -> dict:
    """The model's false-alarm and detection chances at one σ, τ."""
    h = limit_for_guarantee(tau / sigma, guarantee)
    p_fa = false_alarm_chance(h, tau / sigma, batches)
    history = loss_history(batches, ONSET, "sudden", loss)
    d = detection_delays(history, sigma, 3.0, DELAY_SIMS, h=h, offset_sd=tau)
    return {"h": h, "p_false_alarm": p_fa, "p_within_4": float(np.mean((d >= 0) & (d <= 4)))}


def table(loss: float, batches: int, guarantee: float) -> str:
    header = "| σ \\ τ | " + " | ".join(f"{t:.2f}" for t in TAUS) + " |"
    lines = [header, "|---|" + "---|" * len(TAUS)]
    for s in SIGMAS:
        cells = [cell(s, t, loss, batches, guarantee) for t in TAUS]
        row = [f"{c['p_false_alarm']:.3f} / {c['p_within_4']:.2f}" for c in cells]
        lines.append(f"| {s:.1f} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def page(args) -> str:
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    command = (
        f"python scripts/alarm_design.py --loss {args.loss:g} --batches {args.batches} "
        f"--guarantee {args.guarantee:g} --page {args.page}"
    )
    losses = sorted({args.loss, 3.0, 6.0})
    parts = [
        "# What the alarm can promise a site: the rule's model\n",
        f"Computed {date.today().isoformat()} on {machine}.",
        f"Regenerate: `{command}`.\n",
        f"Each cell: the chance that a healthy site alarms within {args.batches} charted "
        "batches (the chain's run-length distribution over the baselines' offset) / the "
        "chance that a sudden loss alarms within 4 batches of the batch it appears in, "
        f"the {ONSET + 1}th charted (Monte Carlo, {DELAY_SIMS} histories; an alarm before "
        "it counts as none), at the batch's own sd σ (rows) and the "
        "baselines' shared error τ (columns), points of D1, the limit set as `ingest` "
        f"sets it at the {args.guarantee * 100:g} % guarantee. With a unit of the fleet per "
        "batch τ falls as 1 / √n with n baselines of as many units; batches of their "
        "baselines' own units have the smallest σ and τ. What a network measured of both: "
        '`docs/network-study.md` (median σ and τ), `docs/network.md` ("Few runs"). The '
        "rule and its model: `railopt/monitor.py`.\n",
    ]
    for loss in losses:
        parts += [f"## A sudden loss of {loss:g} %\n"]
        parts += [table(loss, args.batches, args.guarantee), ""]
    return "\n".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loss", type=float, default=4.0, help="the sudden loss, %% of EI")
    ap.add_argument("--batches", type=int, default=48, help="charted batches of a healthy site")
    ap.add_argument("--guarantee", type=float, default=GUARANTEE)
    ap.add_argument("--page", default="docs/alarm-design.md")
    args = ap.parse_args(argv)
    if not 0.5 <= args.guarantee < 1.0:
        ap.error(f"--guarantee must be at least 0.5 and below 1, not {args.guarantee:g}")
    if args.batches < 1 or not args.loss > 0:
        ap.error("--batches must be at least 1 and --loss positive")
    text = page(args)
    Path(args.page).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
