"""Development tooling, not part of the add-on's runtime (left out of the extension zip):
the virtual scanner (``synthetic``), synthetic subjects with ground truth (``subjects``,
``realistic``, ``dressed``: MakeHuman's CC0 garments via ``makehuman`` in ``capture_poses``),
the demo and walkthrough renders (``demo``), and the benchmarks (``bench``, ``fit_bench``
with ``capture_figures``, ``sns_bench``). May import ``core``, ``blender`` and ``services``;
nothing imports it except ``cli.py`` (its demo / walkthrough / bench commands) and the tests."""
