"""Train–track–bridge simulator: the project's own source of synthetic batches.

Stands beside the analysis (which never imports it) in the place of the independent
laboratory of the paper's Section 6. Modules, bottom up:

- ``fe``: Euler–Bernoulli beam elements, springs, masses, banded Cholesky solves;
- ``track``: rail on discrete three-layer supports with Gaussian-process stiffness;
- ``bridge``: simply supported deck with damage and scatter, soil behind the abutments,
  the assembled :class:`~railopt.simulate.bridge.Structure`, static MR-IL;
- ``irregularity``: unloaded profile from a published track spectrum;
- ``coupled``: vehicle–structure interaction by Newmark-β (average acceleration);
- ``config``: the scenario files (``problems/*.toml``): keys, defaults, validation;
- ``plan``: a scenario resolved into structures, units, runs and batches (the draws);
- ``scenarios``: the plan simulated and written as batches (``railopt simulate``).

Entry point: :func:`railopt.simulate.scenarios.simulate_scenario`.
"""
