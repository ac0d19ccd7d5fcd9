"""Speed against accuracy: render seconds against AO error, for one view of a scene.

The one copy of the machinery behind ``rayfarm tradeoff JOB.toml`` (the user's job)
and ``bench/bench_tradeoff.py`` (the bundled scenes):

* :mod:`~rayfarm.tradeoff.measure`: a :class:`~rayfarm.tradeoff.measure.View` (scene,
  camera, base settings), converged two-seed references, the timed sampler × samples ×
  supersampling grid and the builder / traversal timing table;
* :mod:`~rayfarm.tradeoff.pareto`: the Pareto front (lowest error for a time);
* :mod:`~rayfarm.tradeoff.recommend`: predicted full-size cost and the choice for a
  budget or an error target;
* :mod:`~rayfarm.tradeoff.plot`: log-log plots and error maps as PNGs (numpy, a bitmap
  font, OpenImageIO);
* :mod:`~rayfarm.tradeoff.jobview`: a job's frame as a View at a fraction of its size;
* :mod:`~rayfarm.tradeoff.study`: one study of a job's frame, every step in order;
* :mod:`~rayfarm.tradeoff.report`: the command's CSV, markdown, JSON and output folder;
* :mod:`~rayfarm.tradeoff.commands`: the ``tradeoff`` subcommand.

User documentation: docs/tradeoff.md.
"""
