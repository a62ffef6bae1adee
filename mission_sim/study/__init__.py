"""``ipp study``: grids of whole campaigns through the real service, resumable, summarised.

``config`` reads the YAML file, ``grid`` expands it into runs, ``rundir`` keeps each run's
``done.json``, ``results`` writes ``runs.csv``, ``summary`` the plots and Table I, and
``runner`` flies the runs one after another.
"""
