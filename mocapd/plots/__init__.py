"""Figures: pure functions that take data and write a PNG, SVG or PDF (matplotlib, Agg).

``canvas`` (the optional matplotlib: a figure on the Agg canvas, saving by suffix, the
one-line install hint when it is missing), ``errors`` (``mocapd eval-mocap --plot``:
per-joint error over time and the RMS per joint), ``strip`` (``mocapd animate --png``:
stick-figure frames above each action's weight curve, Table 2 of the paper as a
picture), ``bench`` (``make bench``: a benchmark's figures beside its JSON, with the
reference figures). The functions take arrays and plain values, never an agent or an
evaluation: the commands hand them what their runs produced. matplotlib is an optional
extra (``pip install 'mocapd[plot]'``); nothing here imports it before a figure is drawn.
"""
