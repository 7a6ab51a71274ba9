"""The seed's final test (chapter 6) reproduced in simulation, and the mapping phase (§4.1).

- ``metrics``: pure figures (path RMSE, travel time, AMCL error, 95 % ellipses, map match);
- ``recorder``: ``RunRecord`` (one run's arrays, NPZ + JSON) and the bus ``Recorder``;
- ``analysis``: one run's row of the table; ``report``: the report folder;
- ``runner``: ``amrd experiment`` (fresh simulated world and daemon per T and run);
- ``mapping``: ``amrd experiment mapping`` / ``amrd sim --mapping``.

The full four-T report: ``amrd experiment --out experiment --time-scale 0.5`` (add ``--runs 3``
for mean ± std; ``--map built`` runs the mapping phase first and drives on its map). Half speed
gives every service twice the CPU per sim second on a shared 2-core machine; all timing is on
the sim clock, so the figures are in sim seconds either way.
"""
